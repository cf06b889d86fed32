//! The paper's two test cases as ready-made plants, defined exactly as in `docs/test-cases.md`.
//!
//! * [`mass_spring`]: test case I, a Duffing spring–mass, `m q'' = -k q - k q³ + u`.

pub mod mass_spring;
