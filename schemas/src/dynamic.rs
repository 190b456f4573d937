//! `ros2msg` definitions at run time: a parser, the rosbag2 "full text" builder and a CDR
//! decoder driven by the parsed definition instead of a Rust type.
//!
//! This is what an MCAP reader that knows nothing of our Rust types does with a recording, so it
//! is used in the tests to prove that each `.msg` text describes exactly the bytes we write, and
//! it lets inspection tools print any message of a recording:
//!
//! ```
//! use bilat_schemas::cdr::{encode, RosMessage};
//! use bilat_schemas::dynamic::Schema;
//! use bilat_schemas::msg::StringMsg;
//!
//! let bytes = encode(&StringMsg::from("hi")).unwrap();
//! let schema = Schema::parse(StringMsg::TYPE_NAME, StringMsg::schema_text()).unwrap();
//! let value = schema.decode(&bytes).unwrap();
//! assert_eq!(value.to_json(), serde_json::json!({ "data": "hi" }));
//! ```
//!
//! Supported: all primitive types except `wstring`, nested message types, fixed (`T[3]`),
//! bounded (`T[<=3]`) and unbounded (`T[]`) arrays, bounded strings (`string<=10`); comments,
//! constants (`uint8 FOO=1`) and default values are skipped.

use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;

use crate::SchemaError;
use crate::cdr::{Endianness, check_trailing, split_header};

/// The line of 80 `=` that starts each dependency section of a `ros2msg` full text.
pub const DELIMITER: &str =
    "================================================================================";

/// Deepest nesting of message types a [`Schema`] decodes before it gives up (recursive types).
pub const MAX_DEPTH: usize = 64;

/// A `ros2msg` primitive type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Primitive {
    /// `bool`, one byte 0 or 1.
    Bool,
    /// `byte` (an octet).
    Byte,
    /// `char` (an unsigned 8-bit integer in ROS 2).
    Char,
    /// `int8`.
    Int8,
    /// `uint8`.
    Uint8,
    /// `int16`.
    Int16,
    /// `uint16`.
    Uint16,
    /// `int32`.
    Int32,
    /// `uint32`.
    Uint32,
    /// `int64`.
    Int64,
    /// `uint64`.
    Uint64,
    /// `float32`.
    Float32,
    /// `float64`.
    Float64,
    /// `string` (UTF-8), bounded or not.
    String,
    /// `wstring` (parsed, not decodable).
    Wstring,
}

impl Primitive {
    /// The primitive named `name` in a `.msg` file (bounds such as `string<=10` removed).
    pub fn from_name(name: &str) -> Option<Self> {
        Some(match name {
            "bool" => Self::Bool,
            "byte" => Self::Byte,
            "char" => Self::Char,
            "int8" => Self::Int8,
            "uint8" => Self::Uint8,
            "int16" => Self::Int16,
            "uint16" => Self::Uint16,
            "int32" => Self::Int32,
            "uint32" => Self::Uint32,
            "int64" => Self::Int64,
            "uint64" => Self::Uint64,
            "float32" => Self::Float32,
            "float64" => Self::Float64,
            "string" => Self::String,
            "wstring" => Self::Wstring,
            _ => return None,
        })
    }

    /// Whether an array of this type is a byte blob (`uint8[]`, `byte[]`, `char[]`).
    fn is_octet(self) -> bool {
        matches!(self, Self::Byte | Self::Char | Self::Uint8)
    }
}

/// The type of a field, without its array part.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FieldType {
    /// A primitive.
    Primitive(Primitive),
    /// A message type, resolved to `pkg/Type`.
    Message(String),
}

/// Whether and how a field is an array.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ArrayKind {
    /// One value.
    Single,
    /// `T[n]`: exactly n values, no length on the wire.
    Fixed(usize),
    /// `T[<=n]`: a `u32` count (at most n) then the values.
    Bounded(usize),
    /// `T[]`: a `u32` count then the values.
    Unbounded,
}

/// One field of a message definition.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Field {
    /// Field name.
    pub name: String,
    /// Element type.
    pub ty: FieldType,
    /// Array shape.
    pub array: ArrayKind,
}

/// One parsed `.msg` definition.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MsgDef {
    /// `pkg/Type`.
    pub type_name: String,
    /// Fields in wire order (constants are not fields).
    pub fields: Vec<Field>,
}

impl MsgDef {
    /// The message types this definition refers to, sorted (the order rosbag2 appends them).
    pub fn dependencies(&self) -> BTreeSet<String> {
        self.fields
            .iter()
            .filter_map(|f| match &f.ty {
                FieldType::Message(name) => Some(name.clone()),
                FieldType::Primitive(_) => None,
            })
            .collect()
    }
}

/// `pkg/msg/Type` → `pkg/Type`; other names unchanged.
pub fn normalize_type_name(name: &str) -> String {
    let mut parts = name.split('/');
    match (parts.next(), parts.next(), parts.next(), parts.next()) {
        (Some(pkg), Some("msg"), Some(ty), None) => format!("{pkg}/{ty}"),
        _ => name.to_owned(),
    }
}

/// The package of `pkg/Type` (or `pkg/msg/Type`).
fn package_of(type_name: &str) -> &str {
    type_name.split('/').next().unwrap_or_default()
}

/// Removes a `#` comment that is not inside quotes.
fn strip_comment(line: &str) -> &str {
    let mut quote: Option<char> = None;
    for (i, c) in line.char_indices() {
        match (quote, c) {
            (None, '#') => return &line[..i],
            (None, '"' | '\'') => quote = Some(c),
            (Some(q), c) if c == q => quote = None,
            _ => {}
        }
    }
    line
}

/// Parses a field type token such as `float64[]`, `string<=8[3]` or `std_msgs/Header`, in the
/// package `context`.
fn parse_type(token: &str, context: &str) -> Result<(FieldType, ArrayKind), String> {
    let (base, array) = match token.strip_suffix(']') {
        Some(rest) => {
            let open = rest
                .rfind('[')
                .ok_or_else(|| format!("unbalanced ']' in type {token:?}"))?;
            let inner = &rest[open + 1..];
            let array = if inner.is_empty() {
                ArrayKind::Unbounded
            } else if let Some(n) = inner.strip_prefix("<=") {
                ArrayKind::Bounded(
                    n.parse()
                        .map_err(|_| format!("bad array bound {n:?} in {token:?}"))?,
                )
            } else {
                ArrayKind::Fixed(
                    inner
                        .parse()
                        .map_err(|_| format!("bad array size {inner:?} in {token:?}"))?,
                )
            };
            (&rest[..open], array)
        }
        None => (token, ArrayKind::Single),
    };
    // Bounded strings: string<=N, wstring<=N.
    let unbounded = base.split_once("<=").map_or(base, |(b, _)| b);
    if let Some(p) = Primitive::from_name(unbounded) {
        if unbounded != base && !matches!(p, Primitive::String | Primitive::Wstring) {
            return Err(format!("only strings can be bounded, got {token:?}"));
        }
        return Ok((FieldType::Primitive(p), array));
    }
    let valid = |s: &str| {
        !s.is_empty()
            && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
            && s.starts_with(|c: char| c.is_ascii_alphabetic())
    };
    let resolved = if base.contains('/') {
        normalize_type_name(base)
    } else if base == "Header" {
        "std_msgs/Header".to_owned()
    } else {
        format!("{context}/{base}")
    };
    let mut parts = resolved.split('/');
    match (parts.next(), parts.next(), parts.next()) {
        (Some(pkg), Some(ty), None) if valid(pkg) && valid(ty) => {
            Ok((FieldType::Message(resolved), array))
        }
        _ => Err(format!("unknown or malformed type {token:?}")),
    }
}

/// Parses the text of one `.msg` file (no dependency sections) of type `type_name`
/// (`pkg/Type` or `pkg/msg/Type`; the package resolves relative type names).
pub fn parse_msg(type_name: &str, text: &str) -> Result<MsgDef, SchemaError> {
    let type_name = normalize_type_name(type_name);
    let context = package_of(&type_name).to_owned();
    let mut fields = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = strip_comment(raw).trim();
        if line.is_empty() {
            continue;
        }
        let err = |reason: String| {
            SchemaError::definition(&type_name, format!("line {}: {reason}: {raw:?}", i + 1))
        };
        let (ty_token, rest) = line
            .split_once(char::is_whitespace)
            .ok_or_else(|| err("expected `<type> <name>`".to_owned()))?;
        let rest = rest.trim_start();
        let name_len = rest
            .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
            .unwrap_or(rest.len());
        let name = &rest[..name_len];
        if name.is_empty() || !name.starts_with(|c: char| c.is_ascii_alphabetic()) {
            return Err(err("expected a field name after the type".to_owned()));
        }
        if rest[name_len..].trim_start().starts_with('=') {
            continue; // a constant, not on the wire
        }
        let (ty, array) = parse_type(ty_token, &context).map_err(err)?;
        fields.push(Field {
            name: name.to_owned(),
            ty,
            array,
        });
    }
    Ok(MsgDef { type_name, fields })
}

/// Builds the `ros2msg` full text of `root` the way rosbag2 does: the root's `.msg` text, then
/// for each dependency not yet written (depth first, sorted by name), `"\n"`, [`DELIMITER`],
/// `"\nMSG: pkg/Type\n"` and its text.
///
/// `lookup` returns the `.msg` text of a `pkg/Type`.
pub fn full_text<'a>(
    root: &str,
    lookup: impl Fn(&str) -> Option<&'a str>,
) -> Result<String, SchemaError> {
    fn append<'a>(
        name: &str,
        depth: usize,
        root: &str,
        lookup: &dyn Fn(&str) -> Option<&'a str>,
        seen: &mut BTreeSet<String>,
        out: &mut String,
    ) -> Result<(), SchemaError> {
        if depth > MAX_DEPTH {
            return Err(SchemaError::definition(
                root,
                format!("types nest deeper than {MAX_DEPTH} (a recursive type?)"),
            ));
        }
        let text = lookup(name).ok_or_else(|| {
            SchemaError::definition(root, format!("no .msg definition for {name}"))
        })?;
        out.push_str(text);
        for dep in parse_msg(name, text)?.dependencies() {
            if seen.insert(dep.clone()) {
                let _ = write!(out, "\n{DELIMITER}\nMSG: {dep}\n");
                append(&dep, depth + 1, root, lookup, seen, out)?;
            }
        }
        Ok(())
    }
    let mut out = String::new();
    let mut seen = BTreeSet::new();
    append(
        &normalize_type_name(root),
        0,
        root,
        &lookup,
        &mut seen,
        &mut out,
    )?;
    Ok(out)
}

/// A root type and all the definitions it needs, parsed from a `ros2msg` full text.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Schema {
    /// The root type as given to [`Schema::parse`], for error messages.
    name: String,
    /// The root type as `pkg/Type`.
    root: String,
    defs: BTreeMap<String, MsgDef>,
}

impl Schema {
    /// Parses the full text of `root_type` (as MCAP stores it: the root definition, then
    /// [`DELIMITER`] / `MSG: pkg/Type` sections). Fails if a referenced type has no section.
    pub fn parse(root_type: &str, text: &str) -> Result<Self, SchemaError> {
        let root = normalize_type_name(root_type);
        let mut sections: Vec<(String, String)> = vec![(root.clone(), String::new())];
        let mut lines = text.lines().peekable();
        while let Some(line) = lines.next() {
            if line.trim_end() == DELIMITER {
                let header = lines.next().unwrap_or_default();
                let name = header.strip_prefix("MSG:").map(str::trim).ok_or_else(|| {
                    SchemaError::definition(
                        &root,
                        format!("expected `MSG: pkg/Type` after the delimiter, got {header:?}"),
                    )
                })?;
                sections.push((normalize_type_name(name), String::new()));
                continue;
            }
            if let Some((_, body)) = sections.last_mut() {
                body.push_str(line);
                body.push('\n');
            }
        }
        let mut defs = BTreeMap::new();
        for (name, body) in sections {
            let def = parse_msg(&name, &body)?;
            defs.insert(name, def);
        }
        for def in defs.values() {
            for dep in def.dependencies() {
                if !defs.contains_key(&dep) {
                    return Err(SchemaError::definition(
                        &root,
                        format!(
                            "{} uses {dep} but the text has no `MSG: {dep}` section",
                            def.type_name
                        ),
                    ));
                }
            }
        }
        Ok(Self {
            name: root_type.to_owned(),
            root,
            defs,
        })
    }

    /// The root definition.
    pub fn root(&self) -> &MsgDef {
        &self.defs[&self.root]
    }

    /// A definition by `pkg/Type` (or `pkg/msg/Type`).
    pub fn get(&self, type_name: &str) -> Option<&MsgDef> {
        self.defs.get(&normalize_type_name(type_name))
    }

    /// Decodes CDR bytes (with encapsulation header) of the root type. Never panics; errors name
    /// the root type and the payload offset.
    pub fn decode(&self, bytes: &[u8]) -> Result<Value, SchemaError> {
        let (endianness, payload) = split_header(&self.name, bytes)?;
        let mut reader = Reader {
            buf: payload,
            pos: 0,
            big_endian: endianness == Endianness::Big,
        };
        let value = self
            .decode_struct(&self.root, &mut reader, 0)
            .map_err(|reason| SchemaError::decode(&self.name, reason))?;
        check_trailing(&self.name, payload.len(), reader.pos)?;
        Ok(value)
    }

    fn decode_struct(&self, name: &str, r: &mut Reader, depth: usize) -> Result<Value, String> {
        if depth > MAX_DEPTH {
            return Err(format!("types nest deeper than {MAX_DEPTH}"));
        }
        let def = self
            .defs
            .get(name)
            .ok_or_else(|| format!("no definition for {name}"))?;
        if def.fields.is_empty() {
            // ROS 2 gives an empty message one dummy uint8 member.
            r.take(1)?;
            return Ok(Value::Struct(Vec::new()));
        }
        let mut out = Vec::with_capacity(def.fields.len());
        for field in &def.fields {
            let value = self
                .decode_field(field, r, depth)
                .map_err(|e| format!("{}.{}: {e}", def.type_name, field.name))?;
            out.push((field.name.clone(), value));
        }
        Ok(Value::Struct(out))
    }

    fn decode_field(&self, field: &Field, r: &mut Reader, depth: usize) -> Result<Value, String> {
        let count = match field.array {
            ArrayKind::Single => return self.decode_one(&field.ty, r, depth),
            ArrayKind::Fixed(n) => n,
            ArrayKind::Bounded(max) => {
                let n = r.u32()? as usize;
                if n > max {
                    return Err(format!("{n} elements, more than the bound {max}"));
                }
                n
            }
            ArrayKind::Unbounded => r.u32()? as usize,
        };
        // Every element takes at least one byte: a count beyond what is left is corrupt, and
        // checking it first keeps memory bounded by the input.
        if count > r.remaining() {
            return Err(format!(
                "{count} elements at payload offset {} but only {} bytes left",
                r.pos,
                r.remaining()
            ));
        }
        if let FieldType::Primitive(p) = field.ty
            && p.is_octet()
        {
            return Ok(Value::Bytes(r.take(count)?.to_vec()));
        }
        let mut items = Vec::with_capacity(count);
        for _ in 0..count {
            items.push(self.decode_one(&field.ty, r, depth)?);
        }
        Ok(Value::Array(items))
    }

    fn decode_one(&self, ty: &FieldType, r: &mut Reader, depth: usize) -> Result<Value, String> {
        match ty {
            FieldType::Message(name) => self.decode_struct(name, r, depth + 1),
            FieldType::Primitive(p) => r.primitive(*p),
        }
    }
}

/// A decoded value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// `bool`.
    Bool(bool),
    /// Signed integers.
    Int(i64),
    /// Unsigned integers, `byte` and `char`.
    Uint(u64),
    /// `float32` and `float64`.
    Float(f64),
    /// `string`.
    String(String),
    /// Arrays of `uint8`, `byte` or `char`.
    Bytes(Vec<u8>),
    /// Other arrays.
    Array(Vec<Value>),
    /// A message: (field name, value) in definition order.
    Struct(Vec<(String, Value)>),
}

impl Value {
    /// The value of field `name` of a [`Value::Struct`].
    pub fn get(&self, name: &str) -> Option<&Value> {
        match self {
            Self::Struct(fields) => fields.iter().find(|(n, _)| n == name).map(|(_, v)| v),
            _ => None,
        }
    }

    /// As JSON, the way `serde_json` writes the matching Rust type: byte arrays as arrays of
    /// numbers, non-finite floats as `null`.
    pub fn to_json(&self) -> serde_json::Value {
        use serde_json::Value as J;
        match self {
            Self::Bool(b) => J::Bool(*b),
            Self::Int(i) => J::from(*i),
            Self::Uint(u) => J::from(*u),
            Self::Float(f) => J::from(*f),
            Self::String(s) => J::String(s.clone()),
            Self::Bytes(b) => J::Array(b.iter().map(|&x| J::from(x)).collect()),
            Self::Array(items) => J::Array(items.iter().map(Self::to_json).collect()),
            Self::Struct(fields) => J::Object(
                fields
                    .iter()
                    .map(|(n, v)| (n.clone(), v.to_json()))
                    .collect(),
            ),
        }
    }
}

/// Bounds-checked CDR reader; `pos` is relative to after the encapsulation header.
struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    big_endian: bool,
}

impl<'a> Reader<'a> {
    fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        if n > self.remaining() {
            return Err(format!(
                "truncated: {n} bytes needed at payload offset {}, {} left",
                self.pos,
                self.remaining()
            ));
        }
        let out = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(out)
    }

    fn align(&mut self, n: usize) -> Result<(), String> {
        let pad = (n - self.pos % n) % n;
        self.take(pad).map(|_| ())
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], String> {
        self.align(N)?;
        let mut a = [0; N];
        a.copy_from_slice(self.take(N)?);
        if self.big_endian {
            a.reverse();
        }
        Ok(a) // now little-endian
    }

    fn u32(&mut self) -> Result<u32, String> {
        self.array::<4>().map(u32::from_le_bytes)
    }

    fn primitive(&mut self, p: Primitive) -> Result<Value, String> {
        Ok(match p {
            Primitive::Bool => match self.take(1)?[0] {
                0 => Value::Bool(false),
                1 => Value::Bool(true),
                b => return Err(format!("bool byte {b}, expected 0 or 1")),
            },
            Primitive::Byte | Primitive::Char | Primitive::Uint8 => {
                Value::Uint(u64::from(self.take(1)?[0]))
            }
            Primitive::Int8 => Value::Int(i64::from(self.take(1)?[0] as i8)),
            Primitive::Int16 => Value::Int(i64::from(i16::from_le_bytes(self.array()?))),
            Primitive::Uint16 => Value::Uint(u64::from(u16::from_le_bytes(self.array()?))),
            Primitive::Int32 => Value::Int(i64::from(i32::from_le_bytes(self.array()?))),
            Primitive::Uint32 => Value::Uint(u64::from(u32::from_le_bytes(self.array()?))),
            Primitive::Int64 => Value::Int(i64::from_le_bytes(self.array()?)),
            Primitive::Uint64 => Value::Uint(u64::from_le_bytes(self.array()?)),
            Primitive::Float32 => Value::Float(f64::from(f32::from_le_bytes(self.array()?))),
            Primitive::Float64 => Value::Float(f64::from_le_bytes(self.array()?)),
            Primitive::String => {
                let len = self.u32()? as usize;
                let bytes = self.take(len)?;
                let text = match bytes.split_last() {
                    Some((0, text)) => text,
                    Some((b, _)) => {
                        return Err(format!("string not NUL-terminated (last byte {b:#04x})"));
                    }
                    None => bytes, // some DDS vendors send "" as length 0
                };
                Value::String(
                    std::str::from_utf8(text)
                        .map_err(|e| format!("string is not UTF-8: {e}"))?
                        .to_owned(),
                )
            }
            Primitive::Wstring => return Err("wstring is not supported".to_owned()),
        })
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;
    use crate::cdr::{CDR_LE_HEADER, RosMessage, encode};
    use crate::msg::{ActionChunk, EpisodeMeta, Image, JointState, Observation};

    #[test]
    fn parses_fields_arrays_constants_and_comments() {
        let text = "# a comment\n\
                    uint8 MODE_A=1   # constant\n\
                    string NAME = \"x # not a comment\"\n\
                    int32 count 5    # default value\n\
                    float64[3] xyz\n\
                    string<=8[<=2] tags\n\
                    Other other\n\
                    geometry_msgs/msg/Point[] points\n\
                    Header h\n";
        let def = parse_msg("pkg/msg/Thing", text).unwrap();
        assert_eq!(def.type_name, "pkg/Thing");
        let got: Vec<(&str, &FieldType, ArrayKind)> = def
            .fields
            .iter()
            .map(|f| (f.name.as_str(), &f.ty, f.array))
            .collect();
        assert_eq!(
            got,
            vec![
                (
                    "count",
                    &FieldType::Primitive(Primitive::Int32),
                    ArrayKind::Single
                ),
                (
                    "xyz",
                    &FieldType::Primitive(Primitive::Float64),
                    ArrayKind::Fixed(3)
                ),
                (
                    "tags",
                    &FieldType::Primitive(Primitive::String),
                    ArrayKind::Bounded(2)
                ),
                (
                    "other",
                    &FieldType::Message("pkg/Other".to_owned()),
                    ArrayKind::Single
                ),
                (
                    "points",
                    &FieldType::Message("geometry_msgs/Point".to_owned()),
                    ArrayKind::Unbounded
                ),
                (
                    "h",
                    &FieldType::Message("std_msgs/Header".to_owned()),
                    ArrayKind::Single
                ),
            ]
        );
        assert_eq!(
            def.dependencies().into_iter().collect::<Vec<_>>(),
            ["geometry_msgs/Point", "pkg/Other", "std_msgs/Header"]
        );
    }

    #[test]
    fn bad_lines_are_errors_with_line_numbers() {
        let e = parse_msg("p/T", "int32 ok\nfloat64\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("p/T") && e.contains("line 2"), "{e}");
        let e = parse_msg("p/T", "int32[x] a\n").unwrap_err().to_string();
        assert!(e.contains("bad array size"), "{e}");
        let e = parse_msg("p/T", "a/b/c/d x\n").unwrap_err().to_string();
        assert!(e.contains("malformed type"), "{e}");
    }

    #[test]
    fn missing_dependency_section_is_an_error() {
        let e = Schema::parse("p/T", "std_msgs/Header header\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("no `MSG: std_msgs/Header` section"), "{e}");
        let e = full_text("p/T", |n| (n == "p/T").then_some("q/U u\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("no .msg definition for q/U"), "{e}");
    }

    #[test]
    fn recursive_types_are_errors_not_stack_overflows() {
        // Like rosbag2, `seen` stops the text recursion: p/T's own section is appended once.
        let text = full_text("p/T", |_| Some("T[] children\n")).unwrap();
        assert_eq!(text.matches("MSG: p/T").count(), 1);
        let text = format!("p/T t\n\n{DELIMITER}\nMSG: p/T\np/T t\n");
        let schema = Schema::parse("p/T", &text).unwrap();
        let mut bytes = CDR_LE_HEADER.to_vec();
        bytes.extend_from_slice(&[0; 64]);
        let e = schema.decode(&bytes).unwrap_err().to_string();
        assert!(e.contains("nest deeper"), "{e}");
    }

    #[test]
    fn decodes_fixed_bounded_and_nested() {
        let text = format!(
            "int8 a\nfloat64[2] b\nint16[<=3] c\np/In[] d\nbool e\n\n{DELIMITER}\nMSG: p/In\nuint16 x\n"
        );
        let schema = Schema::parse("p/msg/T", &text).unwrap();
        #[rustfmt::skip]
        let payload: Vec<u8> = vec![
            0xFF,                                   // 0: a = -1
            0, 0, 0, 0, 0, 0, 0,                    // 1: pad to 8
            0, 0, 0, 0, 0, 0, 0xF0, 0x3F,           // 8: b[0] = 1.0
            0, 0, 0, 0, 0, 0, 0x00, 0x40,           // 16: b[1] = 2.0
            2, 0, 0, 0,                             // 24: c count 2
            7, 0, 0xF9, 0xFF,                       // 28: c = [7, -7]
            1, 0, 0, 0,                             // 32: d count 1
            9, 0,                                   // 36: d[0].x = 9
            1,                                      // 38: e = true
        ];
        let mut bytes = CDR_LE_HEADER.to_vec();
        bytes.extend_from_slice(&payload);
        let v = schema.decode(&bytes).unwrap();
        assert_eq!(
            v.to_json(),
            serde_json::json!({"a": -1, "b": [1.0, 2.0], "c": [7, -7], "d": [{"x": 9}], "e": true})
        );
        assert_eq!(v.get("e"), Some(&Value::Bool(true)));
        // Bound exceeded.
        let mut over = bytes.clone();
        over[4 + 24] = 4;
        let e = schema.decode(&over).unwrap_err().to_string();
        assert!(
            e.contains("p/T.c: 4 elements, more than the bound 3"),
            "{e}"
        );
    }

    #[test]
    fn huge_count_is_rejected_before_allocating() {
        let schema = Schema::parse(JointState::TYPE_NAME, JointState::schema_text()).unwrap();
        let mut bytes = encode(&JointState::default()).unwrap();
        bytes[4 + 16..4 + 20].copy_from_slice(&[0xFF; 4]); // name count
        let e = schema.decode(&bytes).unwrap_err().to_string();
        assert!(
            e.starts_with(
                "cannot decode sensor_msgs/msg/JointState: sensor_msgs/JointState.name: 4294967295 elements"
            ),
            "{e}"
        );
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(1000))]

        #[test]
        fn dynamic_decode_never_panics(body in proptest::collection::vec(any::<u8>(), 0..200)) {
            for (name, text) in [
                (JointState::TYPE_NAME, JointState::schema_text()),
                (Image::TYPE_NAME, Image::schema_text()),
                (EpisodeMeta::TYPE_NAME, EpisodeMeta::schema_text()),
                (Observation::TYPE_NAME, Observation::schema_text()),
                (ActionChunk::TYPE_NAME, ActionChunk::schema_text()),
            ] {
                let schema = Schema::parse(name, text).unwrap();
                let mut bytes = CDR_LE_HEADER.to_vec();
                bytes.extend_from_slice(&body);
                let _ = schema.decode(&bytes);
                let _ = schema.decode(&body);
            }
        }

        #[test]
        fn parser_never_panics(text in "\\PC{0,200}") {
            let _ = parse_msg("p/T", &text);
            let _ = Schema::parse("p/T", &text);
        }
    }
}
