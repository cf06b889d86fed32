//! Numbers in messages: plain when moderate, `{:e}` when huge or tiny.
//!
//! A leaf module (it uses nothing of the crate), so that every layer's errors can use it
//! without a cycle through [`crate::error`].

/// A number for a message: plain when moderate, `{:e}` when huge or tiny (no 300-digit
/// expansions of `1e-300`).
pub fn num(x: f64) -> String {
    let a = x.abs();
    if x == 0.0 || !x.is_finite() || (1e-4..1e6).contains(&a) {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

pub(crate) fn non_finite(what: &str, index: usize) -> String {
    match (what, index) {
        ("horizon", 0) => "horizon: t0 is not finite".to_string(),
        ("horizon", _) => "horizon: tf is not finite".to_string(),
        _ => format!("{what}: entry {index} is not finite"),
    }
}
