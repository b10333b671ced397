//! Field paths into a message (`linear.x`, `data[0]`, `position[1]`, `header.stamp.sec`) and
//! the values they reach, the same for every message encoding.

use std::borrow::Cow;
use std::fmt;

use anyhow::{Result, bail, ensure};

/// One step of a field path: a field by name, or an element of a list by index.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Seg {
    Field(String),
    Index(usize),
}

/// A parsed field path.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FieldPath {
    pub text: String,
    pub segs: Vec<Seg>,
}

impl FieldPath {
    pub fn parse(text: &str) -> Result<FieldPath> {
        let bad = |why: &str| anyhow::anyhow!("field path '{text}': {why} (expected e.g. 'linear.x' or 'data[0]')");
        let mut segs = Vec::new();
        for part in text.split('.') {
            let (name, mut rest) = part.split_at(part.find('[').unwrap_or(part.len()));
            if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
                return Err(bad(&format!("'{part}' is not a field name")));
            }
            segs.push(Seg::Field(name.to_string()));
            while !rest.is_empty() {
                let close = rest.find(']').ok_or_else(|| bad("unclosed '['"))?;
                let index =
                    rest[1..close].parse().map_err(|_| bad(&format!("'{}' is not an index", &rest[1..close])))?;
                segs.push(Seg::Index(index));
                rest = &rest[close + 1..];
                if !rest.is_empty() && !rest.starts_with('[') {
                    return Err(bad("text after ']'"));
                }
            }
        }
        Ok(FieldPath { text: text.to_string(), segs })
    }

    /// A path of one field, for the image fields a decoder reads itself.
    pub fn field(name: &str) -> FieldPath {
        FieldPath { text: name.to_string(), segs: vec![Seg::Field(name.to_string())] }
    }
}

impl fmt::Display for FieldPath {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str(&self.text)
    }
}

/// What a path reaches: a number, a string or raw bytes (an image's data).
#[derive(Clone, Debug, PartialEq)]
pub enum Value<'a> {
    Num(f64),
    Text(Cow<'a, str>),
    Bytes(Cow<'a, [u8]>),
}

impl<'a> Value<'a> {
    pub fn num(&self, path: &FieldPath) -> Result<f64> {
        match self {
            Value::Num(v) => Ok(*v),
            _ => bail!("field '{path}' is not a number"),
        }
    }
    pub fn text(self, path: &FieldPath) -> Result<Cow<'a, str>> {
        match self {
            Value::Text(t) => Ok(t),
            _ => bail!("field '{path}' is not a string"),
        }
    }
    pub fn bytes(self, path: &FieldPath) -> Result<Cow<'a, [u8]>> {
        match self {
            Value::Bytes(b) => Ok(b),
            _ => bail!("field '{path}' is not a byte array"),
        }
    }
}

/// Checks an index against a list's length, with the message users need.
pub fn check_index(path: &FieldPath, index: usize, len: usize) -> Result<()> {
    ensure!(index < len, "field '{path}': index {index} is out of range, the list has {len} elements");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_fields_and_indices() {
        let p = FieldPath::parse("a.b[2][3].c").unwrap();
        let f = |s: &str| Seg::Field(s.into());
        assert_eq!(p.segs, vec![f("a"), f("b"), Seg::Index(2), Seg::Index(3), f("c")]);
        for bad in ["", "a..b", "a[", "a[x]", "a[1]b", "a-b"] {
            assert!(FieldPath::parse(bad).is_err(), "{bad}");
        }
    }
}
