//! RIHS01 type hashes (REP 2011): what rmw_zenoh puts in every topic key expression and
//! liveliness token, so that nodes only match publishers of the same type *definition*.
//!
//! The hash is SHA-256 over a JSON rendering of the type's description and every type it
//! references (sorted by name): field names and types only — no comments, constants or
//! default values — in the exact layout Python's `json.dumps` gives (`", "` and `": "`
//! separators), which is how `rosidl` computes it. Type ids are those of
//! `type_description_interfaces/msg/FieldType`.

use sha2::{Digest, Sha256};

use crate::definitions::{body, dependencies};
use crate::error::Result;
use crate::idl::{BaseType, Field, Primitive, Repeat, parse_fields};

/// `type_description_interfaces/msg/FieldType` id of a single value of `base`, and its
/// string bound.
fn element_id(base: &BaseType) -> (u8, u64) {
    match base {
        BaseType::Nested(_) => (1, 0),
        BaseType::Primitive(p) => (
            match p {
                Primitive::Int8 => 2,
                Primitive::Uint8 => 3,
                Primitive::Int16 => 4,
                Primitive::Uint16 => 5,
                Primitive::Int32 => 6,
                Primitive::Uint32 => 7,
                Primitive::Int64 => 8,
                Primitive::Uint64 => 9,
                Primitive::Float32 => 10,
                Primitive::Float64 => 11,
                Primitive::Bool => 15,
                Primitive::Byte => 16,
            },
            0,
        ),
        BaseType::String(None) => (17, 0),
        BaseType::String(Some(n)) => (21, *n),
    }
}

fn field_json(f: &Field) -> String {
    let (id, string_capacity) = element_id(&f.base);
    let (offset, capacity) = match f.repeat {
        Repeat::Single => (0, 0),
        Repeat::Array(n) => (48, n),
        Repeat::Bounded(n) => (96, n),
        Repeat::Unbounded => (144, 0),
    };
    let nested = match &f.base {
        BaseType::Nested(n) => n.as_str(),
        _ => "",
    };
    format!(
        "{{\"name\": \"{}\", \"type\": {{\"type_id\": {}, \"capacity\": {capacity}, \"string_capacity\": {string_capacity}, \"nested_type_name\": \"{nested}\"}}}}",
        f.name,
        u32::from(id) + offset
    )
}

fn description_json(type_name: &str) -> Result<String> {
    let mut fields = parse_fields(type_name, body(type_name)?)?;
    if fields.is_empty() {
        // What rosidl gives an empty message.
        fields.push(Field {
            name: "structure_needs_at_least_one_member".into(),
            base: BaseType::Primitive(Primitive::Uint8),
            repeat: Repeat::Single,
        });
    }
    let fields: Vec<String> = fields.iter().map(field_json).collect();
    Ok(format!("{{\"type_name\": \"{type_name}\", \"fields\": [{}]}}", fields.join(", ")))
}

/// The JSON the hash is taken over (names are validated ASCII identifiers, so no escaping is
/// ever needed).
pub fn hashed_json(type_name: &str) -> Result<String> {
    let mut referenced = dependencies(type_name)?;
    referenced.sort();
    let referenced: Vec<String> = referenced.iter().map(|t| description_json(t)).collect::<Result<_>>()?;
    Ok(format!(
        "{{\"type_description\": {}, \"referenced_type_descriptions\": [{}]}}",
        description_json(type_name)?,
        referenced.join(", ")
    ))
}

/// `RIHS01_<64 hex digits>` of `type_name` (`pkg/msg/Type`).
pub fn rihs01(type_name: &str) -> Result<String> {
    let digest = Sha256::digest(hashed_json(type_name)?.as_bytes());
    let hex: String = digest.iter().map(|b| format!("{b:02x}")).collect();
    Ok(format!("RIHS01_{hex}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The values `rosbags` 0.11.9 computes for the Jazzy definitions (Twist's also appears in
    /// rmw_zenoh's documentation); the Python interop test checks every type against
    /// `rosbags` at run time as well.
    #[test]
    fn known_hashes() {
        assert_eq!(
            rihs01("geometry_msgs/msg/Twist").unwrap(),
            "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
        );
        assert_eq!(
            rihs01("std_msgs/msg/Bool").unwrap(),
            "RIHS01_feb91e995ff9ebd09c0cb3d2aed18b11077585839fb5db80193b62d74528f6c9"
        );
        assert_eq!(
            rihs01("nav_msgs/msg/Odometry").unwrap(),
            "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0"
        );
    }
}
