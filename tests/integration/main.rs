//! The integration tests, as one test crate (one link instead of one per file).
//!
//! Each module is one area: run one with `cargo test --release --test integration -- <module>::`.

mod analysis;
mod architecture;
mod bad_input;
mod cart_friction;
mod cli;
mod closed_form;
mod collocation;
mod common;
mod event_sensitivity;
mod expression_plant;
mod mathematics;
mod no_panic;
mod range;
mod stick_slip;
mod test_case_one;
mod test_case_two;
