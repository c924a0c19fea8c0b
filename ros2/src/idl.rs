//! The `.msg` language, as far as hashing and composing definitions need it: a body's fields
//! with their types, constants and defaults recognised and set aside.
//!
//! ```text
//! # comment
//! uint8 SOURCE_POLICY=0            constant (not a field)
//! float64 x 0                      field with a default value (defaults are not hashed)
//! Point position                   nested type, resolved in the defining package
//! std_msgs/Header header           nested type of another package
//! float64[36] covariance           fixed array; T[] unbounded, T[<=N] bounded sequence
//! string<=8 tag                    bounded string
//! ```
//!
//! Type names are normalised to `pkg/msg/Type`; a bare `Header` means `std_msgs/msg/Header`,
//! as in rosidl.

use crate::error::{Error, Result};

/// A primitive field type, named as in `.msg` files (`char` is rosidl's alias of `uint8`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Primitive {
    /// `bool`.
    Bool,
    /// `byte` (an octet).
    Byte,
    /// `int8`.
    Int8,
    /// `uint8` (and `char`).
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
}

impl Primitive {
    fn parse(s: &str) -> Option<Primitive> {
        Some(match s {
            "bool" => Primitive::Bool,
            "byte" => Primitive::Byte,
            "int8" => Primitive::Int8,
            "uint8" | "char" => Primitive::Uint8,
            "int16" => Primitive::Int16,
            "uint16" => Primitive::Uint16,
            "int32" => Primitive::Int32,
            "uint32" => Primitive::Uint32,
            "int64" => Primitive::Int64,
            "uint64" => Primitive::Uint64,
            "float32" => Primitive::Float32,
            "float64" => Primitive::Float64,
            _ => return None,
        })
    }
}

/// The element type of a field.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum BaseType {
    /// A primitive.
    Primitive(Primitive),
    /// `string`, or `string<=N` with `Some(N)`.
    String(Option<u64>),
    /// Another message, by its normalised name.
    Nested(String),
}

/// Whether and how a field repeats its element type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Repeat {
    /// One value.
    Single,
    /// `T[N]`.
    Array(u64),
    /// `T[<=N]`.
    Bounded(u64),
    /// `T[]`.
    Unbounded,
}

/// One field of a message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Field {
    /// The field's name.
    pub name: String,
    /// Its element type.
    pub base: BaseType,
    /// Its repetition.
    pub repeat: Repeat,
}

/// Normalises a type reference made inside package `package`: `Type` → `package/msg/Type`,
/// `pkg/Type` → `pkg/msg/Type`, `pkg/msg/Type` unchanged, bare `Header` → `std_msgs/msg/Header`.
pub fn resolve_type(reference: &str, package: &str) -> Result<String> {
    let bad = |reason: &str| Error::Definition { type_name: reference.to_string(), reason: reason.to_string() };
    let parts: Vec<&str> = reference.split('/').collect();
    let ok = |s: &str| !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
    if !parts.iter().all(|p| ok(p)) {
        return Err(bad("not a type name (letters, digits, `_`, separated by `/`)"));
    }
    Ok(match parts.as_slice() {
        ["Header"] => "std_msgs/msg/Header".to_string(),
        [t] => format!("{package}/msg/{t}"),
        [p, t] => format!("{p}/msg/{t}"),
        [p, "msg", t] => format!("{p}/msg/{t}"),
        _ => return Err(bad("expected `Type`, `pkg/Type` or `pkg/msg/Type`")),
    })
}

/// The package of a normalised type name.
pub fn package_of(type_name: &str) -> &str {
    type_name.split('/').next().unwrap_or(type_name)
}

/// The fields of a `.msg` body defining `type_name` (normalised `pkg/msg/Type`).
pub fn parse_fields(type_name: &str, body: &str) -> Result<Vec<Field>> {
    let package = package_of(type_name);
    let err = |line: usize, reason: String| Error::Definition {
        type_name: type_name.to_string(),
        reason: format!("line {}: {reason}", line + 1),
    };
    let mut fields: Vec<Field> = Vec::new();
    for (i, raw) in body.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let Some((ty, after)) = line.split_once(char::is_whitespace) else {
            return Err(err(i, format!("{line:?} is not `type name`")));
        };
        let after = after.trim_start();
        let name_end = after.find(|c: char| c.is_whitespace() || c == '=').unwrap_or(after.len());
        let name = &after[..name_end];
        // `type NAME=value` (or `type NAME = value`) is a constant, not a field; what follows a
        // field's name is its default value, which may itself contain `=`.
        if after[name_end..].trim_start().starts_with('=') {
            continue;
        }
        let name_ok = name.chars().next().is_some_and(|c| c.is_ascii_lowercase())
            && name.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_');
        if !name_ok {
            return Err(err(i, format!("field name {name:?} is not lower_snake_case")));
        }
        if fields.iter().any(|f| f.name == name) {
            return Err(err(i, format!("field {name:?} defined twice")));
        }
        let (base, repeat) = parse_type(ty, package).map_err(|reason| err(i, reason))?;
        fields.push(Field { name: name.to_string(), base, repeat });
    }
    Ok(fields)
}

fn parse_type(ty: &str, package: &str) -> std::result::Result<(BaseType, Repeat), String> {
    let number = |s: &str| s.parse::<u64>().map_err(|_| format!("{s:?} is not a size in {ty:?}"));
    let (element, repeat) = match ty.find('[') {
        None => (ty, Repeat::Single),
        Some(open) => {
            let inner = ty[open + 1..].strip_suffix(']').ok_or_else(|| format!("unclosed `[` in {ty:?}"))?;
            let repeat = if inner.is_empty() {
                Repeat::Unbounded
            } else if let Some(n) = inner.strip_prefix("<=") {
                Repeat::Bounded(number(n)?)
            } else {
                Repeat::Array(number(inner)?)
            };
            (&ty[..open], repeat)
        }
    };
    let base = if let Some(p) = Primitive::parse(element) {
        BaseType::Primitive(p)
    } else if element == "string" {
        BaseType::String(None)
    } else if let Some(n) = element.strip_prefix("string<=") {
        BaseType::String(Some(number(n)?))
    } else if element.starts_with("wstring") {
        return Err(format!("{element:?}: wide strings are not supported"));
    } else {
        BaseType::Nested(resolve_type(element, package).map_err(|e| e.to_string())?)
    };
    Ok((base, repeat))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_constants_defaults_and_comments() {
        let body = "# c\nuint8 A=0\nuint8 B = 1\nstd_msgs/Header header\nfloat64 x 0  # default\nPoint p\nfloat64[36] c\nuint8[] d\nint32[<=4] e\nstring<=8 s\n";
        let f = parse_fields("geometry_msgs/msg/T", body).unwrap();
        let names: Vec<_> = f.iter().map(|f| f.name.as_str()).collect();
        assert_eq!(names, ["header", "x", "p", "c", "d", "e", "s"]);
        assert_eq!(f[0].base, BaseType::Nested("std_msgs/msg/Header".into()));
        assert_eq!(f[2].base, BaseType::Nested("geometry_msgs/msg/Point".into()));
        assert_eq!(f[3].repeat, Repeat::Array(36));
        assert_eq!(f[4].repeat, Repeat::Unbounded);
        assert_eq!(f[5].repeat, Repeat::Bounded(4));
        assert_eq!(f[6].base, BaseType::String(Some(8)));
    }

    #[test]
    fn malformed_lines_are_named() {
        for (body, needle) in [
            ("float64\n", "line 1"),
            ("float64 X\n", "lower_snake_case"),
            ("float64 x\nfloat64 x\n", "twice"),
            ("float64[ x\n", "unclosed"),
            ("float64[a] x\n", "not a size"),
            ("wstring w\n", "wide"),
            ("a/b/c/d x\n", "expected"),
        ] {
            let e = parse_fields("p/msg/T", body).unwrap_err().to_string();
            assert!(e.contains(needle), "{body:?}: {e}");
        }
    }
}
