//! Reading fields from a channel's messages by the channel's message encoding and schema:
//! `cdr` with a `ros2msg` schema (rosbag2), `protobuf` with a FileDescriptorSet (Foxglove, pve),
//! and `json` (any schema, or none). No generated code: the schema in the file is enough.

use std::borrow::Cow;

use anyhow::{Context, Result, bail, ensure};
use prost_reflect::{DescriptorPool, DynamicMessage, Kind, MessageDescriptor};

use super::path::{FieldPath, Seg, Value, check_index};
use super::ros2msg;

/// How one channel's messages are read.
pub enum Codec {
    Cdr(ros2msg::Schema),
    Protobuf(MessageDescriptor),
    Json,
}

/// One message, decoded as far as its encoding needs before fields are read (cdr: not at all).
pub enum Decoded<'a> {
    Cdr(&'a ros2msg::Schema, &'a [u8]),
    Protobuf(DynamicMessage),
    Json(serde_json::Value),
}

impl Codec {
    /// The codec for a channel: its message encoding, and its schema's name, encoding and data.
    pub fn new(message_encoding: &str, schema: Option<(&str, &str, &[u8])>) -> Result<Codec> {
        match (message_encoding, schema) {
            ("cdr", Some((name, "ros2msg", data))) => {
                let text = std::str::from_utf8(data).context("ros2msg schema is not UTF-8")?;
                Ok(Codec::Cdr(ros2msg::Schema::parse(name, text)?))
            }
            ("cdr", Some((_, enc, _))) => bail!("cdr messages with a '{enc}' schema: expected a ros2msg schema"),
            ("protobuf", Some((name, "protobuf", data))) => {
                let pool = DescriptorPool::decode(data).context("protobuf schema is not a valid FileDescriptorSet")?;
                let desc = pool
                    .get_message_by_name(name)
                    .with_context(|| format!("protobuf schema does not define message '{name}'"))?;
                Ok(Codec::Protobuf(desc))
            }
            ("protobuf", Some((_, enc, _))) => bail!("protobuf messages with a '{enc}' schema: expected protobuf"),
            ("json", _) => Ok(Codec::Json),
            (enc, None) if enc != "json" => bail!("'{enc}' messages without a schema cannot be decoded"),
            (enc, _) => bail!("message encoding '{enc}' is not supported: expected cdr, protobuf or json"),
        }
    }

    /// Checks that `path` names a number, string or byte field of this channel's messages, by
    /// the schema (JSON has none: its paths are checked in each message).
    pub fn check(&self, path: &FieldPath) -> Result<()> {
        match self {
            Codec::Cdr(s) => s.check(path),
            Codec::Protobuf(d) => check_protobuf(d, path),
            Codec::Json => Ok(()),
        }
    }

    pub fn decode<'a>(&'a self, data: &'a [u8]) -> Result<Decoded<'a>> {
        Ok(match self {
            Codec::Cdr(s) => Decoded::Cdr(s, data),
            Codec::Protobuf(d) => {
                Decoded::Protobuf(DynamicMessage::decode(d.clone(), data).context("undecodable protobuf message")?)
            }
            Codec::Json => Decoded::Json(serde_json::from_slice(data).context("message is not valid JSON")?),
        })
    }
}

impl Decoded<'_> {
    pub fn get(&self, path: &FieldPath) -> Result<Value<'_>> {
        match self {
            Decoded::Cdr(s, data) => s.get(data, path),
            Decoded::Protobuf(m) => protobuf_get(m, path),
            Decoded::Json(v) => json_get(v, path),
        }
    }

    pub fn num(&self, path: &FieldPath) -> Result<f64> {
        self.get(path)?.num(path)
    }

    /// A byte field: raw bytes, or (JSON) a base64 string as Foxglove's JSON schemas carry them.
    pub fn bytes(&self, path: &FieldPath) -> Result<Cow<'_, [u8]>> {
        match self.get(path)? {
            Value::Text(t) if matches!(self, Decoded::Json(_)) => {
                use base64::Engine;
                let b = base64::engine::general_purpose::STANDARD
                    .decode(t.as_bytes())
                    .with_context(|| format!("field '{path}' is not base64"))?;
                Ok(Cow::Owned(b))
            }
            v => v.bytes(path),
        }
    }
}

fn check_protobuf(desc: &MessageDescriptor, path: &FieldPath) -> Result<()> {
    let mut msg = Some(desc.clone());
    let mut list = false;
    let mut kind = None;
    for seg in &path.segs {
        match seg {
            Seg::Index(_) => {
                ensure!(list, "field path '{path}': not a list where an index is given");
                list = false;
            }
            Seg::Field(name) => {
                ensure!(!list, "field path '{path}': a list needs an index before '.{name}'");
                let m = msg
                    .take()
                    .with_context(|| format!("field path '{path}': '{name}' is inside a non-message field"))?;
                let f = m.get_field_by_name(name).with_context(|| {
                    let names: Vec<String> = m.fields().map(|f| f.name().to_string()).collect();
                    format!(
                        "field path '{path}': {} has no field '{name}' (it has {})",
                        m.full_name(),
                        names.join(", ")
                    )
                })?;
                list = f.is_list();
                if let Kind::Message(sub) = f.kind() {
                    msg = Some(sub);
                }
                kind = Some(f.kind());
            }
        }
    }
    ensure!(!list && msg.is_none(), "field path '{path}' ends at a message or a list: add a field name or an index");
    ensure!(kind.is_some(), "field path '{path}' is empty");
    Ok(())
}

fn protobuf_get<'a>(m: &'a DynamicMessage, path: &FieldPath) -> Result<Value<'a>> {
    let mut value: Option<Cow<'a, prost_reflect::Value>> = None;
    for seg in &path.segs {
        let next = match (seg, value.as_deref()) {
            (Seg::Field(name), None) => m.get_field_by_name(name),
            (Seg::Field(name), Some(prost_reflect::Value::Message(sub))) => {
                sub.get_field_by_name(name).map(|c| Cow::Owned(c.into_owned()))
            }
            (Seg::Index(i), Some(prost_reflect::Value::List(items))) => {
                check_index(path, *i, items.len())?;
                Some(Cow::Owned(items[*i].clone()))
            }
            _ => bail!("field path '{path}' does not fit the message"),
        };
        value = Some(next.with_context(|| format!("field path '{path}': no such field"))?);
    }
    use prost_reflect::Value as P;
    let value = value.with_context(|| format!("field path '{path}' is empty"))?;
    // Strings and bytes borrowed from the message where they were set (image data: no copy).
    if let Cow::Borrowed(v) = value {
        match v {
            P::String(s) => return Ok(Value::Text(Cow::Borrowed(s))),
            P::Bytes(b) => return Ok(Value::Bytes(Cow::Borrowed(b))),
            _ => {}
        }
    }
    Ok(match value.as_ref() {
        P::Bool(b) => Value::Num(*b as u8 as f64),
        P::I32(v) | P::EnumNumber(v) => Value::Num(*v as f64),
        P::I64(v) => Value::Num(*v as f64),
        P::U32(v) => Value::Num(*v as f64),
        P::U64(v) => Value::Num(*v as f64),
        P::F32(v) => Value::Num(*v as f64),
        P::F64(v) => Value::Num(*v),
        P::String(s) => Value::Text(Cow::Owned(s.clone())),
        P::Bytes(b) => Value::Bytes(Cow::Owned(b.to_vec())),
        _ => bail!("field path '{path}' ends at a message or a list"),
    })
}

fn json_get<'a>(root: &'a serde_json::Value, path: &FieldPath) -> Result<Value<'a>> {
    let mut v = root;
    for seg in &path.segs {
        v = match seg {
            Seg::Field(name) => {
                v.get(name.as_str()).with_context(|| format!("field path '{path}': no field '{name}'"))?
            }
            Seg::Index(i) => {
                let items = v.as_array().with_context(|| format!("field path '{path}': not a list at [{i}]"))?;
                check_index(path, *i, items.len())?;
                &items[*i]
            }
        };
    }
    Ok(match v {
        serde_json::Value::Number(n) => Value::Num(n.as_f64().context("number out of range")?),
        serde_json::Value::Bool(b) => Value::Num(*b as u8 as f64),
        serde_json::Value::String(s) => Value::Text(Cow::Borrowed(s)),
        _ => bail!("field path '{path}' ends at a JSON object, list or null"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_encodings_and_schemas_are_named() {
        let e = Codec::new("cbor", Some(("x", "cbor", b""))).err().unwrap().to_string();
        assert!(e.contains("'cbor' is not supported"), "{e}");
        let e = Codec::new("cdr", Some(("x", "omgidl", b""))).err().unwrap().to_string();
        assert!(e.contains("'omgidl' schema"), "{e}");
        let e = Codec::new("protobuf", None).err().unwrap().to_string();
        assert!(e.contains("without a schema"), "{e}");
        let e = Codec::new("protobuf", Some(("foxglove.Nope", "protobuf", b""))).err().unwrap().to_string();
        assert!(e.contains("foxglove.Nope"), "{e}");
        let json = Codec::new("json", None).unwrap();
        let m = json.decode(br#"{"a": {"b": [1.5, 2]}, "s": "aGk="}"#).unwrap();
        assert_eq!(m.num(&FieldPath::parse("a.b[1]").unwrap()).unwrap(), 2.0);
        assert_eq!(&*m.bytes(&FieldPath::field("s")).unwrap(), b"hi");
        assert!(m.num(&FieldPath::parse("a.c").unwrap()).unwrap_err().to_string().contains("no field 'c'"));
    }
}
