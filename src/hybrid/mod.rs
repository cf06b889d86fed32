//! Hybrid plants: smooth modes joined by events (guards and resets).
//!
//! * [`saltation`]: how sensitivities and state transition matrices cross an event (the jump
//!   or saltation matrices, and `∂τ/∂η`).
pub mod saltation;
