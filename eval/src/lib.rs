//! `tacsushi-eval`: rollouts' ratings in, the paper's outcome statistics out.
//!
//! [`input`] reads and checks CSV or JSONL ratings (5 human, 3 VLM per rollout), [`stats`]
//! computes the composite score, per-rollout success labels, success rates with Wilson
//! intervals, ID/OOD/pooled rates and the human-VLM MAE per category, [`report`] prints them
//! as a table or versioned JSON, and [`plot`] draws the paper's success figure (PNG and SVG).
//! The rules are those of the TacSushi paper (Eq. 6), as set out in `docs/scoring.md`.
//!
//! Standalone: it depends on no other crate of the workspace (ratings from anywhere
//! can be scored), and must never depend on the server, the executor or a network.

pub mod input;
pub mod plot;
pub mod report;
pub mod stats;

pub use input::{Format, InputError, LoadError, Rollout, Split, load, parse};
pub use stats::{Evaluation, Interval, Z95, evaluate, wilson};
