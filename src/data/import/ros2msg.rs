//! ROS 2 messages as rosbag2 records them in MCAP: a `ros2msg` schema (the message definition
//! text, followed by each type it uses after a `MSG: pkg/Type` line) and `cdr` message data
//! (a 4-byte encapsulation header, then the fields in order, each aligned to its own size from
//! the end of the header; strings and sequences are prefixed with a uint32 length).
//!
//! Only what a field path needs is decoded: the fields before it are skipped.

use std::borrow::Cow;
use std::collections::HashMap;

use anyhow::{Context, Result, bail, ensure};

use super::path::{FieldPath, Seg, Value, check_index};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Prim {
    Bool,
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl Prim {
    fn size(self) -> usize {
        match self {
            Prim::Bool | Prim::I8 | Prim::U8 => 1,
            Prim::I16 | Prim::U16 => 2,
            Prim::I32 | Prim::U32 | Prim::F32 => 4,
            Prim::I64 | Prim::U64 | Prim::F64 => 8,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
enum Type {
    Prim(Prim),
    String,
    /// A message type, by its full name (`geometry_msgs/Vector3`).
    Msg(String),
}

#[derive(Clone, Debug, PartialEq)]
enum Count {
    One,
    Fixed(usize),
    /// A sequence, bounded or not: a uint32 count precedes the elements.
    Seq,
}

#[derive(Clone, Debug, PartialEq)]
struct FieldDef {
    name: String,
    ty: Type,
    count: Count,
}

/// A parsed `ros2msg` schema: the top-level type and every type it refers to.
#[derive(Clone, Debug)]
pub struct Schema {
    pub name: String,
    types: HashMap<String, Vec<FieldDef>>,
}

/// `pkg/msg/Type` and `pkg/Type` name the same type.
fn normalise(name: &str) -> String {
    name.replace("/msg/", "/")
}

impl Schema {
    pub fn parse(name: &str, text: &str) -> Result<Schema> {
        let top = normalise(name);
        let mut types = HashMap::new();
        let mut current = top.clone();
        let mut fields = Vec::new();
        for (i, raw) in text.lines().enumerate() {
            let line = raw.split('#').next().unwrap_or("").trim();
            if line.starts_with("====") {
                types.insert(std::mem::take(&mut current), std::mem::take(&mut fields));
                continue;
            }
            if let Some(dep) = line.strip_prefix("MSG:") {
                current = normalise(dep.trim());
                continue;
            }
            if line.is_empty() {
                continue;
            }
            let mut words = line.split_whitespace();
            let (Some(ty), Some(field)) = (words.next(), words.next()) else {
                bail!("ros2msg schema of {name}, line {}: expected 'type name', found '{line}'", i + 1);
            };
            // Constants (`uint8 RGB8=1` or `string FOO = "x"`) take no space in a message.
            if field.contains('=') || words.next() == Some("=") {
                continue;
            }
            let package = current.split('/').next().unwrap_or("");
            fields.push(
                parse_field(ty, field, package).with_context(|| format!("ros2msg schema of {name}, line {}", i + 1))?,
            );
        }
        types.insert(current, fields);
        types.retain(|k, _| !k.is_empty());
        let schema = Schema { name: top, types };
        // Every referenced type must be defined.
        for defs in schema.types.values() {
            for f in defs {
                if let Type::Msg(t) = &f.ty {
                    ensure!(schema.types.contains_key(t), "ros2msg schema of {name}: type {t} is used but not defined");
                }
            }
        }
        ensure!(schema.types.contains_key(&schema.name), "ros2msg schema of {name}: no definition of {name}");
        Ok(schema)
    }

    /// Checks that `path` names a field, and that it ends at a number, string or byte list.
    pub fn check(&self, path: &FieldPath) -> Result<()> {
        let mut ty = Type::Msg(self.name.clone());
        let mut count = Count::One;
        for seg in &path.segs {
            match seg {
                Seg::Index(_) => {
                    ensure!(count != Count::One, "field path '{path}': not a list where an index is given");
                    count = Count::One;
                }
                Seg::Field(name) => {
                    ensure!(count == Count::One, "field path '{path}': a list needs an index before '.{name}'");
                    let Type::Msg(t) = &ty else {
                        bail!("field path '{path}': '{name}' is inside a non-message field")
                    };
                    let defs = &self.types[t];
                    let f = defs.iter().find(|f| &f.name == name).with_context(|| {
                        let names: Vec<&str> = defs.iter().map(|f| f.name.as_str()).collect();
                        format!("field path '{path}': {t} has no field '{name}' (it has {})", names.join(", "))
                    })?;
                    (ty, count) = (f.ty.clone(), f.count.clone());
                }
            }
        }
        match (&ty, &count) {
            (Type::Prim(_) | Type::String, Count::One) => Ok(()),
            (Type::Prim(Prim::U8 | Prim::I8), _) => Ok(()),
            _ => bail!("field path '{path}' ends at a message or a list: add a field name or an index"),
        }
    }

    /// The value at `path` in one `cdr` message.
    pub fn get<'a>(&self, data: &'a [u8], path: &FieldPath) -> Result<Value<'a>> {
        ensure!(data.len() >= 4, "cdr message of {} bytes: shorter than its encapsulation header", data.len());
        let little = match data[1] {
            1 | 3 => true,
            0 | 2 => false,
            k => bail!("cdr encapsulation kind {k}: expected CDR (0 or 1)"),
        };
        let mut c = Cursor { buf: &data[4..], pos: 0, little };
        let mut defs = &self.types[&self.name];
        let mut segs = path.segs.iter().peekable();
        while let Some(Seg::Field(name)) = segs.next() {
            for f in defs {
                if &f.name != name {
                    c.skip(self, f)?;
                    continue;
                }
                let index = match segs.peek() {
                    Some(Seg::Index(i)) => {
                        let i = *i;
                        segs.next();
                        Some(i)
                    }
                    _ => None,
                };
                let n = match f.count {
                    Count::One => None,
                    Count::Fixed(n) => Some(n),
                    Count::Seq => Some(c.u32()? as usize),
                };
                match (n, index) {
                    (None, _) => {}
                    (Some(n), None) => {
                        // A whole byte list (image data).
                        let Type::Prim(Prim::U8 | Prim::I8) = f.ty else { bail!("field '{path}' is a list") };
                        return Ok(Value::Bytes(Cow::Borrowed(c.take(n)?)));
                    }
                    (Some(n), Some(i)) => {
                        check_index(path, i, n)?;
                        for _ in 0..i {
                            c.skip_one(self, &f.ty)?;
                        }
                    }
                }
                match &f.ty {
                    Type::Prim(p) => return c.prim(*p).map(Value::Num),
                    Type::String => return c.string().map(Value::Text),
                    Type::Msg(t) => {
                        defs = &self.types[t];
                        break;
                    }
                }
            }
        }
        bail!("field path '{path}' does not end at a value (check it with the schema first)")
    }
}

fn parse_field(ty: &str, name: &str, package: &str) -> Result<FieldDef> {
    let (base, count) = match ty.find('[') {
        None => (ty, Count::One),
        Some(open) => {
            let inner = ty[open + 1..].strip_suffix(']').with_context(|| format!("bad array type '{ty}'"))?;
            let count = if inner.is_empty() || inner.starts_with("<=") {
                Count::Seq
            } else {
                Count::Fixed(inner.parse().with_context(|| format!("bad array size in '{ty}'"))?)
            };
            (&ty[..open], count)
        }
    };
    // Bounded strings (`string<=10`) are strings.
    let base = base.split("<=").next().unwrap_or(base);
    let ty = match base {
        "bool" => Type::Prim(Prim::Bool),
        "byte" | "uint8" | "char" => Type::Prim(Prim::U8),
        "int8" => Type::Prim(Prim::I8),
        "int16" => Type::Prim(Prim::I16),
        "uint16" => Type::Prim(Prim::U16),
        "int32" => Type::Prim(Prim::I32),
        "uint32" => Type::Prim(Prim::U32),
        "int64" => Type::Prim(Prim::I64),
        "uint64" => Type::Prim(Prim::U64),
        "float32" => Type::Prim(Prim::F32),
        "float64" => Type::Prim(Prim::F64),
        "string" => Type::String,
        "wstring" => bail!("wstring fields are not supported"),
        "Header" => Type::Msg("std_msgs/Header".into()),
        t if t.contains('/') => Type::Msg(normalise(t)),
        t => Type::Msg(format!("{package}/{t}")),
    };
    Ok(FieldDef { name: name.to_string(), ty, count })
}

struct Cursor<'a> {
    buf: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> Cursor<'a> {
    fn align(&mut self, n: usize) {
        self.pos = self.pos.div_ceil(n) * n;
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.buf.len()).with_context(|| {
            format!("cdr message truncated: {n} bytes wanted at offset {}, {} in all", self.pos, self.buf.len())
        })?;
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn bytes<const N: usize>(&mut self) -> Result<[u8; N]> {
        self.align(N);
        let mut b: [u8; N] = self.take(N)?.try_into().expect("N bytes");
        if !self.little {
            b.reverse();
        }
        Ok(b)
    }

    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.bytes()?))
    }

    fn prim(&mut self, p: Prim) -> Result<f64> {
        Ok(match p {
            Prim::Bool => (self.take(1)?[0] != 0) as u8 as f64,
            Prim::U8 => self.take(1)?[0] as f64,
            Prim::I8 => self.take(1)?[0] as i8 as f64,
            Prim::I16 => i16::from_le_bytes(self.bytes()?) as f64,
            Prim::U16 => u16::from_le_bytes(self.bytes()?) as f64,
            Prim::I32 => i32::from_le_bytes(self.bytes()?) as f64,
            Prim::U32 => u32::from_le_bytes(self.bytes()?) as f64,
            Prim::I64 => i64::from_le_bytes(self.bytes()?) as f64,
            Prim::U64 => u64::from_le_bytes(self.bytes()?) as f64,
            Prim::F32 => f32::from_le_bytes(self.bytes()?) as f64,
            Prim::F64 => f64::from_le_bytes(self.bytes()?),
        })
    }

    fn string(&mut self) -> Result<Cow<'a, str>> {
        let n = self.u32()? as usize;
        let raw = self.take(n)?;
        let raw = raw.strip_suffix(&[0]).unwrap_or(raw);
        Ok(String::from_utf8_lossy(raw))
    }

    fn skip(&mut self, schema: &Schema, f: &FieldDef) -> Result<()> {
        let n = match f.count {
            Count::One => return self.skip_one(schema, &f.ty),
            Count::Fixed(n) => n,
            Count::Seq => self.u32()? as usize,
        };
        if let Type::Prim(p) = f.ty {
            if n > 0 {
                self.align(p.size());
            }
            self.take(n * p.size())?;
            return Ok(());
        }
        for _ in 0..n {
            self.skip_one(schema, &f.ty)?;
        }
        Ok(())
    }

    fn skip_one(&mut self, schema: &Schema, ty: &Type) -> Result<()> {
        match ty {
            Type::Prim(p) => {
                self.align(p.size());
                self.take(p.size())?;
            }
            Type::String => {
                let n = self.u32()? as usize;
                self.take(n)?;
            }
            Type::Msg(t) => {
                for f in &schema.types[t] {
                    self.skip(schema, f)?;
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const JOINT_STATE: &str = "std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n\
        ================================================================================\nMSG: std_msgs/Header\n\
        builtin_interfaces/Time stamp\nstring frame_id\n\
        ================================================================================\nMSG: builtin_interfaces/Time\n\
        int32 sec\nuint32 nanosec\n";

    /// A JointState in cdr, laid out by hand: header, names ["j0"], position [1.5], velocity
    /// [-2.25, 4.0], effort [].
    fn joint_state() -> Vec<u8> {
        let mut b = vec![0, 1, 0, 0];
        let mut p = Vec::new();
        let align = |p: &mut Vec<u8>, n: usize| p.resize(p.len().div_ceil(n) * n, 0);
        p.extend(7i32.to_le_bytes());
        p.extend(9u32.to_le_bytes());
        p.extend(4u32.to_le_bytes());
        p.extend(b"cam\0");
        p.extend(1u32.to_le_bytes());
        p.extend(3u32.to_le_bytes());
        p.extend(b"j0\0");
        align(&mut p, 4);
        p.extend(1u32.to_le_bytes());
        align(&mut p, 8);
        p.extend(1.5f64.to_le_bytes());
        p.extend(2u32.to_le_bytes());
        align(&mut p, 8);
        p.extend((-2.25f64).to_le_bytes());
        p.extend(4.0f64.to_le_bytes());
        p.extend(0u32.to_le_bytes());
        b.extend(p);
        b
    }

    #[test]
    fn reads_fields_by_path() {
        let s = Schema::parse("sensor_msgs/msg/JointState", JOINT_STATE).unwrap();
        let m = joint_state();
        let get = |p: &str| {
            let path = FieldPath::parse(p).unwrap();
            s.check(&path).unwrap();
            s.get(&m, &path).unwrap()
        };
        assert_eq!(get("position[0]"), Value::Num(1.5));
        assert_eq!(get("velocity[1]"), Value::Num(4.0));
        assert_eq!(get("header.stamp.nanosec"), Value::Num(9.0));
        assert_eq!(get("header.frame_id"), Value::Text("cam".into()));
        assert_eq!(get("name[0]"), Value::Text("j0".into()));
        let e = s.get(&m, &FieldPath::parse("effort[0]").unwrap()).unwrap_err().to_string();
        assert!(e.contains("out of range"), "{e}");
        let e = s.check(&FieldPath::parse("header.stamp.secs").unwrap()).unwrap_err().to_string();
        assert!(e.contains("no field 'secs'") && e.contains("sec, nanosec"), "{e}");
        assert!(s.check(&FieldPath::parse("position").unwrap()).is_err());
        let e = s.get(&m[..30], &FieldPath::parse("velocity[1]").unwrap()).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
    }
}
