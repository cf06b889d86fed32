//! The paper's two test cases and a second friction plant as ready-made plants, defined exactly
//! as in `docs/test-cases.md`.
//!
//! * [`mass_spring`]: test case I, a Duffing spring–mass, `m q'' = -k q - k q³ + u`.
//! * [`flexible_link`]: test case II, a flexible link on a geared motor with (smoothed or exact)
//!   Coulomb friction; [`flexible_link::exact`] plans it with exact friction through the generic
//!   [`crate::friction`] layer; [`crate::friction::smoothed`] plans it with smoothed friction at
//!   small `ε`.
//! * [`cart_friction`]: a cart with Coulomb friction and stiction pulling a payload through a
//!   spring, the second friction plant (planned only through the generic [`crate::friction`] API).

pub mod cart_friction;
pub mod flexible_link;
pub mod mass_spring;
