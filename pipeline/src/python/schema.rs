//! What a worker's result must hold, checked before the result is taken for a stage's output.

use serde_json::Value;

/// The JSON type a result key must have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Integer,
    Number,
    String,
    Bool,
    Array,
    Object,
    /// Present, any value (also `null`).
    Any,
}

impl Kind {
    fn matches(self, v: &Value) -> bool {
        match self {
            Kind::Integer => v.is_i64() || v.is_u64(),
            Kind::Number => v.is_number(),
            Kind::String => v.is_string(),
            Kind::Bool => v.is_boolean(),
            Kind::Array => v.is_array(),
            Kind::Object => v.is_object(),
            Kind::Any => true,
        }
    }
    fn describe(self) -> &'static str {
        match self {
            Kind::Integer => "an integer",
            Kind::Number => "a number",
            Kind::String => "a string",
            Kind::Bool => "a boolean",
            Kind::Array => "a list",
            Kind::Object => "an object",
            Kind::Any => "any value",
        }
    }
}

/// What a worker's result must hold: required keys and their types. `ResultSchema::ANY_OBJECT`
/// (no keys) still requires a JSON object without an `error` key.
#[derive(Debug, Clone, Copy)]
pub struct ResultSchema {
    pub required: &'static [(&'static str, Kind)],
}

impl ResultSchema {
    pub const ANY_OBJECT: ResultSchema = ResultSchema { required: &[] };

    /// `Ok` or the first problem, in words (`missing key 'pairs' (an integer)`).
    pub fn check(&self, v: &Value) -> Result<(), String> {
        let Some(map) = v.as_object() else {
            return Err(format!("expected a JSON object, got {}", short_json(v)));
        };
        if let Some(e) = map.get("error") {
            return Err(format!("it carries an error ({})", short_json(e)));
        }
        for (key, kind) in self.required {
            match map.get(*key) {
                None => return Err(format!("missing key '{key}' ({})", kind.describe())),
                Some(x) if !kind.matches(x) => return Err(format!("key '{key}' should be {}, got {}", kind.describe(), short_json(x))),
                Some(_) => {}
            }
        }
        Ok(())
    }
}

fn short_json(v: &Value) -> String {
    let s = v.to_string();
    if s.chars().count() > 80 {
        format!("{}…", s.chars().take(80).collect::<String>())
    } else {
        s
    }
}
