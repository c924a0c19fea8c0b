//! ROS names: node names, namespaces and topic names, validated and resolved as rcl does, so
//! that a topic in the agent's config means what it would in a launch file.
//!
//! - A node name is one token: letters, digits and `_`, not starting with a digit.
//! - A namespace is absolute: `/`, or `/token/token…` (no trailing `/`).
//! - A topic name is absolute (`/a/b`), relative to the node's namespace (`a/b`), or private to
//!   the node (`~`, `~/a`). Substitutions (`{node}`) are not supported and refused.

use crate::error::{Error, Result};

/// rmw's limit on a fully qualified name's length.
const MAX_NAME_LEN: usize = 255;

fn bad(name: &str, reason: impl Into<String>) -> Error {
    Error::Name { name: name.to_string(), reason: reason.into() }
}

fn check_token(name: &str, token: &str) -> Result<()> {
    if token.is_empty() {
        return Err(bad(name, "empty token (`//`, or a leading or trailing `/`)"));
    }
    if token.starts_with(|c: char| c.is_ascii_digit()) {
        return Err(bad(name, format!("token {token:?} starts with a digit")));
    }
    if let Some(c) = token.chars().find(|c| !(c.is_ascii_alphanumeric() || *c == '_')) {
        return Err(bad(name, format!("character {c:?} is not allowed (letters, digits, `_`, `/`, a leading `~`)")));
    }
    Ok(())
}

/// Checks a node name.
pub fn validate_node_name(name: &str) -> Result<()> {
    if name.len() > MAX_NAME_LEN {
        return Err(bad(name, format!("longer than {MAX_NAME_LEN} characters")));
    }
    check_token(name, name)
}

/// Checks a namespace.
pub fn validate_namespace(ns: &str) -> Result<()> {
    if ns.len() > MAX_NAME_LEN {
        return Err(bad(ns, format!("longer than {MAX_NAME_LEN} characters")));
    }
    let Some(rest) = ns.strip_prefix('/') else {
        return Err(bad(ns, "a namespace must be absolute (start with `/`)"));
    };
    if rest.is_empty() {
        return Ok(());
    }
    rest.split('/').try_for_each(|t| check_token(ns, t))
}

/// The fully qualified name of `topic` for node `node` in namespace `ns`.
pub fn resolve_topic(topic: &str, ns: &str, node: &str) -> Result<String> {
    validate_namespace(ns)?;
    validate_node_name(node)?;
    let prefix = if ns == "/" { String::new() } else { ns.to_string() };
    let resolved = if topic.starts_with('/') {
        topic.to_string()
    } else if topic == "~" {
        format!("{prefix}/{node}")
    } else if let Some(rest) = topic.strip_prefix("~/") {
        format!("{prefix}/{node}/{rest}")
    } else if topic.is_empty() {
        return Err(bad(topic, "empty topic name"));
    } else {
        format!("{prefix}/{topic}")
    };
    if topic.contains('{') {
        return Err(bad(topic, "substitutions such as `{node}` are not supported"));
    }
    if resolved.len() > MAX_NAME_LEN {
        return Err(bad(topic, format!("resolves to more than {MAX_NAME_LEN} characters")));
    }
    resolved[1..].split('/').try_for_each(|t| check_token(topic, t))?;
    Ok(resolved)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topics_resolve_as_rcl_does() {
        assert_eq!(resolve_topic("cmd_vel", "/robot1", "agent").unwrap(), "/robot1/cmd_vel");
        assert_eq!(resolve_topic("camera/image", "/", "agent").unwrap(), "/camera/image");
        assert_eq!(resolve_topic("/odom", "/robot1", "agent").unwrap(), "/odom");
        assert_eq!(resolve_topic("~/status", "/a/b", "agent").unwrap(), "/a/b/agent/status");
        assert_eq!(resolve_topic("~", "/", "agent").unwrap(), "/agent");
    }

    #[test]
    fn invalid_names_are_refused_with_the_rule() {
        for (topic, needle) in [
            ("", "empty"),
            ("a//b", "empty token"),
            ("a/", "empty token"),
            ("1a", "digit"),
            ("a-b", "not allowed"),
            ("a~", "not allowed"),
            ("{node}/x", "substitutions"),
        ] {
            let e = resolve_topic(topic, "/", "agent").unwrap_err().to_string();
            assert!(e.contains(needle), "{topic:?}: {e}");
        }
        assert!(validate_namespace("robot").unwrap_err().to_string().contains("absolute"));
        assert!(validate_namespace("/robot/").is_err());
        assert!(validate_node_name("my node").is_err());
        assert!(validate_node_name("9lives").is_err());
        validate_namespace("/").unwrap();
        validate_namespace("/fleet/robot_1").unwrap();
    }
}
