//! A small JSON5 writer: objects, lists and scalars with `//` comments, so a generated Zenoh
//! config carries the reason for each setting and each access rule next to it. Output is plain
//! JSON plus comments and unquoted identifier keys, which Zenoh's JSON5 parser reads.

use std::fmt::Write;

/// A JSON5 value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// A string (JSON-escaped on output).
    Str(String),
    /// A boolean.
    Bool(bool),
    /// An integer.
    Int(i64),
    /// A list of (comment, value).
    List(Vec<(Option<String>, Value)>),
    /// An object of (comment, key, value), in order.
    Map(Vec<(Option<String>, String, Value)>),
}

impl Value {
    /// A string value.
    pub fn str(s: impl Into<String>) -> Self {
        Value::Str(s.into())
    }

    /// A list of strings.
    pub fn strs<S: AsRef<str>>(items: impl IntoIterator<Item = S>) -> Self {
        Value::List(items.into_iter().map(|s| (None, Value::str(s.as_ref()))).collect())
    }

    /// An empty object, to fill with [`Value::set`].
    pub fn map() -> Self {
        Value::Map(vec![])
    }

    /// Adds `key: value` to an object, with an optional comment above it (no-op on non-objects,
    /// which only this module builds).
    pub fn set(mut self, comment: Option<&str>, key: &str, value: Value) -> Self {
        if let Value::Map(entries) = &mut self {
            entries.push((comment.map(str::to_owned), key.to_owned(), value));
        }
        self
    }

    /// Renders the value as a JSON5 document.
    pub fn render(&self) -> String {
        let mut out = String::new();
        self.write(&mut out, 0);
        out.push('\n');
        out
    }

    fn is_scalar(&self) -> bool {
        !matches!(self, Value::List(_) | Value::Map(_))
    }

    fn write(&self, out: &mut String, indent: usize) {
        match self {
            Value::Str(s) => out.push_str(&quote(s)),
            Value::Bool(b) => out.push_str(if *b { "true" } else { "false" }),
            Value::Int(i) => {
                let _ = write!(out, "{i}");
            }
            Value::List(items) if items.iter().all(|(c, v)| c.is_none() && v.is_scalar()) => {
                out.push('[');
                for (i, (_, v)) in items.iter().enumerate() {
                    if i > 0 {
                        out.push_str(", ");
                    }
                    v.write(out, indent);
                }
                out.push(']');
            }
            Value::List(items) => {
                out.push_str("[\n");
                for (comment, v) in items {
                    comment_lines(out, comment.as_deref(), indent + 1);
                    pad(out, indent + 1);
                    v.write(out, indent + 1);
                    out.push_str(",\n");
                }
                pad(out, indent);
                out.push(']');
            }
            Value::Map(entries) => {
                out.push_str("{\n");
                for (comment, key, v) in entries {
                    comment_lines(out, comment.as_deref(), indent + 1);
                    pad(out, indent + 1);
                    out.push_str(&map_key(key));
                    out.push_str(": ");
                    v.write(out, indent + 1);
                    out.push_str(",\n");
                }
                pad(out, indent);
                out.push('}');
            }
        }
    }
}

fn pad(out: &mut String, indent: usize) {
    out.push_str(&"  ".repeat(indent));
}

/// Writes `comment` as `//` lines (one per line of the comment).
fn comment_lines(out: &mut String, comment: Option<&str>, indent: usize) {
    for line in comment.into_iter().flat_map(str::lines) {
        pad(out, indent);
        out.push_str("// ");
        out.push_str(line.trim_end());
        out.push('\n');
    }
}

/// A `//` comment block for the top of a file.
pub fn header(lines: &[&str]) -> String {
    let mut out = String::new();
    for line in lines {
        comment_lines(&mut out, Some(line), 0);
    }
    out
}

fn map_key(key: &str) -> String {
    let ident = key.chars().next().is_some_and(|c| c.is_ascii_alphabetic() || c == '_')
        && key.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
    if ident { key.to_owned() } else { quote(key) }
}

/// A JSON string literal.
fn quote(s: &str) -> String {
    let mut out = String::with_capacity(s.len() + 2);
    out.push('"');
    for c in s.chars() {
        match c {
            '"' => out.push_str("\\\""),
            '\\' => out.push_str("\\\\"),
            '\n' => out.push_str("\\n"),
            '\r' => out.push_str("\\r"),
            '\t' => out.push_str("\\t"),
            c if (c as u32) < 0x20 || c == '\u{2028}' || c == '\u{2029}' => {
                let _ = write!(out, "\\u{:04x}", c as u32);
            }
            c => out.push(c),
        }
    }
    out.push('"');
    out
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]

    use super::*;

    #[test]
    fn renders_comments_and_escapes() {
        let v = Value::map()
            .set(Some("first line\nsecond line"), "mode", Value::str("router"))
            .set(None, "weird-key", Value::Bool(true))
            .set(None, "list", Value::strs(["a\"b", "c\\d"]))
            .set(None, "nested", Value::List(vec![(Some("why".into()), Value::map().set(None, "n", Value::Int(-3)))]));
        let text = v.render();
        assert!(text.contains("  // first line\n  // second line\n  mode: \"router\",\n"), "{text}");
        assert!(text.contains("\"weird-key\": true"), "{text}");
        assert!(text.contains(r#"list: ["a\"b", "c\\d"]"#), "{text}");
        assert!(text.contains("    // why\n    {\n      n: -3,\n    },"), "{text}");
        // Zenoh's parser reads it (unknown keys aside, it is valid JSON5).
        let config = zenoh::Config::from_json5("{ mode: \"peer\", // c\n metadata: { name: \"x\\\"y\" } }").unwrap();
        assert_eq!(config.get_json("mode").unwrap(), "\"peer\"");
    }

    #[test]
    fn control_characters_are_escaped() {
        assert_eq!(quote("a\u{1}b"), "\"a\\u0001b\"");
    }
}
