//! The paper's two test cases as ready-made plants, defined exactly as in `docs/test-cases.md`.
//!
//! * [`cart_friction`]: a cart with Coulomb friction and stiction pulling a payload through a
//!   spring, the second friction plant (planned only through the generic [`crate::friction`] API).
//! * [`mass_spring`]: test case I, a Duffing spring–mass, `m q'' = -k q - k q³ + u`.
//! * [`flexible_link`]: test case II, a flexible link on a geared motor with (smoothed or exact)
//!   Coulomb friction.
//! * [`exact_friction`]: test case II planned with exact friction, as multi-arc problems of
//!   sliding arcs and rest.
//! * [`direct_friction`]: test case II planned by direct single shooting on the real plant (an
//!   independent check of the indirect plans, and the robust exact-friction plan).
//! * [`smoothed_friction`]: test case II with smoothed friction at small `ε`, by `ε`-continuation.
//! * [`stick_slip`]: test case II's real plant, exact Coulomb friction with stiction, simulated
//!   with events.
//! * [`event_sensitivity`]: forward sensitivities of that event-driven plant, with the jump maps
//!   (saltation matrices) at its switches.

pub mod cart_friction;
pub mod direct_friction;
pub mod event_sensitivity;
pub mod exact_friction;
pub mod flexible_link;
pub mod mass_spring;
pub mod smoothed_friction;
pub mod stick_slip;
