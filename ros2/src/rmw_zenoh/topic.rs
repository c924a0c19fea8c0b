//! Data key expressions: where a topic's samples are put.

use crate::error::{Error, Result};

/// The type name rmw_zenoh's type support reports: `pkg/msg/Type` → `pkg::msg::dds_::Type_`.
pub fn dds_type_name(type_name: &str) -> Result<String> {
    match type_name.split('/').collect::<Vec<_>>().as_slice() {
        [pkg, kind @ ("msg" | "srv" | "action"), ty] if !pkg.is_empty() && !ty.is_empty() => {
            Ok(format!("{pkg}::{kind}::dds_::{ty}_"))
        }
        _ => Err(Error::wire("type name", format!("{type_name:?} is not `pkg/msg/Type`"))),
    }
}

/// The inverse of [`dds_type_name`].
pub fn ros_type_name(dds: &str) -> Result<String> {
    let bad = || Error::wire("type name", format!("{dds:?} is not `pkg::msg::dds_::Type_`"));
    match dds.split("::").collect::<Vec<_>>().as_slice() {
        [pkg, kind, "dds_", ty] if !pkg.is_empty() => {
            let ty = ty.strip_suffix('_').filter(|t| !t.is_empty()).ok_or_else(bad)?;
            Ok(format!("{pkg}/{kind}/{ty}"))
        }
        _ => Err(bad()),
    }
}

/// The key expression of `topic` (fully qualified, see [`crate::names::resolve_topic`]) with
/// type `type_name` (`pkg/msg/Type`) and RIHS01 hash `type_hash`, in ROS domain `domain`.
pub fn topic_key_expr(domain: u32, topic: &str, type_name: &str, type_hash: &str) -> Result<String> {
    let stripped = topic.trim_start_matches('/').trim_end_matches('/');
    if stripped.is_empty() {
        return Err(Error::wire("topic key", format!("topic {topic:?} is empty")));
    }
    Ok(format!("{domain}/{stripped}/{}/{type_hash}", dds_type_name(type_name)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn key_expressions_match_rmw_zenoh() {
        let hash = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a";
        assert_eq!(
            topic_key_expr(0, "/robot1/cmd_vel", "geometry_msgs/msg/Twist", hash).unwrap(),
            format!("0/robot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/{hash}")
        );
        assert_eq!(ros_type_name("geometry_msgs::msg::dds_::Twist_").unwrap(), "geometry_msgs/msg/Twist");
        assert!(dds_type_name("Twist").is_err());
        assert!(ros_type_name("geometry_msgs::msg::Twist").is_err());
        assert!(ros_type_name("a::msg::dds_::_").is_err());
        assert!(topic_key_expr(0, "/", "geometry_msgs/msg/Twist", hash).is_err());
    }
}
