//! The evaluation as a human table and as versioned JSON.

use std::fmt::Write;

use serde::Serialize;

use crate::input::{HUMAN_RATERS, VLM_RATERS};
use crate::stats::{Agreement, Evaluation, MethodSummary, RolloutScore, SUCCESS_THRESHOLD, TaskInfo, Z95};

/// The JSON schema identifier; bumped on any incompatible change.
pub const SCHEMA: &str = "tacsushi-eval/1";

/// The scoring rule the numbers were computed with, stated in the JSON.
#[derive(Debug, Serialize)]
pub struct Protocol {
    /// Human ratings per rollout.
    pub human_raters: usize,
    /// VLM ratings per rollout.
    pub vlm_raters: usize,
    /// Weight of the human mean in s_j (5/8).
    pub human_weight: f64,
    /// Weight of the VLM mean in s_j (3/8).
    pub vlm_weight: f64,
    /// Success iff s_j >= this.
    pub success_threshold: f64,
    /// The interval method.
    pub interval: &'static str,
    /// Its normal quantile.
    pub z: f64,
    /// How ID/OOD averages are formed.
    pub split_average: &'static str,
    /// What a category is for the MAE.
    pub agreement_category: &'static str,
}

/// The JSON document `--json` prints.
#[derive(Debug, Serialize)]
pub struct Report<'a> {
    /// [`SCHEMA`].
    pub schema: &'static str,
    /// The input file as given.
    pub input: &'a str,
    /// The scoring rule.
    pub protocol: Protocol,
    /// Rollouts read.
    pub rollout_count: usize,
    /// Tasks in first-appearance order.
    pub tasks: &'a [TaskInfo],
    /// Per method: cells, ID/OOD averages, pooled.
    pub methods: &'a [MethodSummary],
    /// Human-VLM MAE per category.
    pub agreement: &'a [Agreement],
    /// Every rollout's composite and label.
    pub rollouts: &'a [RolloutScore],
}

/// The JSON report (unrounded values; round once when presenting).
pub fn json<'a>(eval: &'a Evaluation, input: &'a str) -> Report<'a> {
    Report {
        schema: SCHEMA,
        input,
        protocol: Protocol {
            human_raters: HUMAN_RATERS,
            vlm_raters: VLM_RATERS,
            human_weight: HUMAN_RATERS as f64 / (HUMAN_RATERS + VLM_RATERS) as f64,
            vlm_weight: VLM_RATERS as f64 / (HUMAN_RATERS + VLM_RATERS) as f64,
            success_threshold: SUCCESS_THRESHOLD,
            interval: "wilson, two-sided 95 %",
            z: Z95,
            split_average: "mean of the per-task rates",
            agreement_category: "task",
        },
        rollout_count: eval.rollouts.len(),
        tasks: &eval.tasks,
        methods: &eval.methods,
        agreement: &eval.agreement,
        rollouts: &eval.rollouts,
    }
}

fn pct(rate: f64) -> String {
    format!("{:.1} %", rate * 100.0)
}

fn width(items: impl Iterator<Item = usize>, min: usize) -> usize {
    items.max().unwrap_or(0).max(min)
}

/// The human-readable report: success per method x task with Wilson intervals, the ID/OOD/
/// pooled summary, the visual-quality scores and the human-VLM MAE per category.
pub fn table(eval: &Evaluation, per_rollout: bool) -> String {
    let mut out = String::new();
    let tw = width(eval.tasks.iter().map(|t| t.task.len()), 11);
    let _ = writeln!(
        out,
        "Success: s_j = (5/8) mean(human) + (3/8) mean(VLM) >= {SUCCESS_THRESHOLD} per rollout; two-sided 95 % Wilson intervals (z = {Z95})"
    );
    for m in &eval.methods {
        let _ = writeln!(out, "\n{}", m.method);
        let _ = writeln!(out, "  {:<tw$}  {:<7}  {:>7}  {:>7}  Wilson 95 %", "task", "split", "k/n", "rate");
        for c in &m.cells {
            let kn = format!("{}/{}", c.k, c.n);
            let _ =
                writeln!(out, "  {:<tw$}  {:<7}  {kn:>7}  {:>7}  [{:.3}, {:.3}]", c.task, c.split, pct(c.rate), c.wilson.lo, c.wilson.hi);
        }
        for (label, avg) in [("ID average", &m.id_average), ("OOD average", &m.ood_average)] {
            if let Some(a) = avg {
                let kn = format!("{}/{}", a.k, a.n);
                let tasks = format!("{} tasks", a.tasks);
                let _ = writeln!(out, "  {label:<tw$}  {tasks:<7}  {kn:>7}  {:>7}", pct(a.rate));
            }
        }
        let p = &m.pooled;
        let kn = format!("{}/{}", p.k, p.n);
        let _ = writeln!(out, "  {:<tw$}  {:<7}  {kn:>7}  {:>7}  [{:.3}, {:.3}]", "pooled", "all", pct(p.rate), p.wilson.lo, p.wilson.hi);
    }

    let mw = width(eval.methods.iter().map(|m| m.method.len()), 6);
    let _ = writeln!(out, "\nSummary (ID/OOD: mean of per-task rates; pooled: all rollouts)");
    let _ = writeln!(out, "  {:<mw$}  {:>8}  {:>8}  {:>8}  pooled Wilson 95 %", "method", "ID", "OOD", "pooled");
    for m in &eval.methods {
        let avg = |a: &Option<crate::stats::SplitAverage>| a.as_ref().map_or("-".to_owned(), |a| pct(a.rate));
        let p = &m.pooled;
        let _ = writeln!(
            out,
            "  {:<mw$}  {:>8}  {:>8}  {:>8}  [{:.3}, {:.3}]",
            m.method,
            avg(&m.id_average),
            avg(&m.ood_average),
            pct(p.rate),
            p.wilson.lo,
            p.wilson.hi
        );
    }

    let _ = writeln!(out, "\nVisual-quality scores (mean +- SEM of rollout means) and human-VLM MAE per category (task)");
    let cw = 13usize.max(mw);
    let tw = width(eval.tasks.iter().map(|t| format!("{} ({})", t.task, t.split).len()), 8);
    let mut head = format!("  {:<tw$}  {:<5}", "category", "group");
    for m in &eval.methods {
        let _ = write!(head, "  {:>cw$}", m.method);
    }
    let _ = writeln!(out, "{head}  {:>5}", "MAE");
    for t in &eval.tasks {
        let mae = eval.agreement.iter().find(|a| a.task == t.task).map_or("-".to_owned(), |a| format!("{:.3}", a.mae));
        for (i, group) in ["human", "VLM"].into_iter().enumerate() {
            let label = if i == 0 { format!("{} ({})", t.task, t.split) } else { String::new() };
            let mut line = format!("  {label:<tw$}  {group:<5}");
            for m in &eval.methods {
                let cell = m.cell(&t.task).map_or("-".to_owned(), |c| {
                    let s = if i == 0 { c.human } else { c.vlm };
                    s.sem.map_or(format!("{:.2}", s.mean), |sem| format!("{:.2} +- {:.2}", s.mean, sem))
                });
                let _ = write!(line, "  {cell:>cw$}");
            }
            if i == 0 {
                let _ = write!(line, "  {mae:>5}");
            }
            let _ = writeln!(out, "{}", line.trim_end());
        }
    }

    if per_rollout {
        let iw = width(eval.rollouts.iter().map(|r| r.rollout_id.len()), 10);
        let _ = writeln!(out, "\nRollouts");
        let _ =
            writeln!(out, "  {:<iw$}  {:<mw$}  {:<tw$}  {:>6}  {:>5}  {:>5}  label", "rollout_id", "method", "task", "human", "VLM", "s_j");
        for r in &eval.rollouts {
            let _ = writeln!(
                out,
                "  {:<iw$}  {:<mw$}  {:<tw$}  {:>6.2}  {:>5.2}  {:>5.3}  {}",
                r.rollout_id,
                r.method,
                r.task,
                r.human_mean,
                r.vlm_mean,
                r.composite,
                if r.success { "success" } else { "failure" }
            );
        }
    }
    out
}
