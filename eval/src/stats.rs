//! The paper's outcome statistics (Eq. 6 and Sec. "Human-VLM Outcome Evaluation").
//!
//! - Composite s_j = (5/8) mean(human) + (3/8) mean(VLM): each of the 8 ratings weighs 1/8,
//!   so s_j = (sum of the 8 ratings) / 8 and the label is decided in integers:
//!   success iff that sum >= 24 (s_j >= 3), per rollout, never from a mean.
//! - Rate per method x task: successes / rollouts of that cell (the paper's n = 20).
//! - ID (OOD) average: the mean of the method's per-task rates over its ID (OOD) tasks, as the
//!   paper averages "over the 3 in-distribution tasks"; with equal n it is also k / n.
//! - Pooled: all of the method's successes over all its rollouts (the paper's n = 100).
//! - Two-sided 95 % Wilson intervals with z = 1.959964 for each task cell and the pool.
//! - Human-VLM agreement per category, where a category is a task (the paper's table rows:
//!   "20 rollouts per method-category cell"): MAE = (1/M) sum over the M methods of
//!   |mean_human - mean_VLM|, each mean over the cell's rollout-level means.

use std::collections::HashMap;

use serde::Serialize;

use crate::input::{HUMAN_RATERS, Rollout, Split, VLM_RATERS};

/// The normal quantile for a two-sided 95 % interval, as the paper gives it.
pub const Z95: f64 = 1.959964;
/// A rollout succeeds when its composite score reaches this.
pub const SUCCESS_THRESHOLD: f64 = 3.0;

/// A closed interval of proportions.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Interval {
    /// Lower bound, in [0, 1].
    pub lo: f64,
    /// Upper bound, in [0, 1].
    pub hi: f64,
}

/// The two-sided Wilson score interval for k successes in n trials; `None` when n = 0.
///
/// centre = (p + z^2/2n) / (1 + z^2/n), half-width = z / (1 + z^2/n) * sqrt(p(1-p)/n + z^2/4n^2),
/// p = k/n. The bounds are clamped to [0, 1] only against rounding (at k = 0 the exact lower
/// bound is 0).
pub fn wilson(k: u32, n: u32, z: f64) -> Option<Interval> {
    if n == 0 || k > n {
        return None;
    }
    let (k, n) = (f64::from(k), f64::from(n));
    let p = k / n;
    let z2 = z * z;
    let denom = 1.0 + z2 / n;
    let centre = (p + z2 / (2.0 * n)) / denom;
    let half = z / denom * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    Some(Interval { lo: (centre - half).max(0.0), hi: (centre + half).min(1.0) })
}

/// Sum of the eight ratings; the composite is this over 8.
fn rating_sum(r: &Rollout) -> u32 {
    r.human.iter().chain(r.vlm.iter()).map(|&x| u32::from(x)).sum()
}

/// The composite score s_j = (5/8) mean(human) + (3/8) mean(VLM).
pub fn composite(r: &Rollout) -> f64 {
    (5.0 / 8.0) * human_mean(r) + (3.0 / 8.0) * vlm_mean(r)
}

/// The success label: s_j >= 3, decided exactly (sum of the 8 ratings >= 24).
pub fn is_success(r: &Rollout) -> bool {
    // 8 * SUCCESS_THRESHOLD = 24. Decided in integers, the rule's exact form: then no float
    // rounding can sit on the boundary (with this formula in f64 none of the 8-rating sums of
    // 24 falls below 3.0 either, but the label should not rest on that).
    rating_sum(r) >= 8 * SUCCESS_THRESHOLD as u32
}

/// Mean of the rollout's human ratings.
pub fn human_mean(r: &Rollout) -> f64 {
    r.human.iter().map(|&x| f64::from(x)).sum::<f64>() / HUMAN_RATERS as f64
}

/// Mean of the rollout's VLM ratings.
pub fn vlm_mean(r: &Rollout) -> f64 {
    r.vlm.iter().map(|&x| f64::from(x)).sum::<f64>() / VLM_RATERS as f64
}

/// One rollout's score and label.
#[derive(Debug, Clone, Serialize)]
pub struct RolloutScore {
    /// Rollout id.
    pub rollout_id: String,
    /// Method.
    pub method: String,
    /// Task.
    pub task: String,
    /// ID or OOD.
    pub split: Split,
    /// Mean of the 5 human ratings.
    pub human_mean: f64,
    /// Mean of the 3 VLM ratings.
    pub vlm_mean: f64,
    /// s_j.
    pub composite: f64,
    /// s_j >= 3.
    pub success: bool,
}

/// Mean and standard error of the mean of a sample (SEM is `None` below 2 values).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct MeanSem {
    /// Arithmetic mean.
    pub mean: f64,
    /// Sample standard deviation (n - 1) over sqrt(n).
    pub sem: Option<f64>,
}

fn mean_sem(values: &[f64]) -> MeanSem {
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let sem = (values.len() >= 2).then(|| (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt() / n.sqrt());
    MeanSem { mean, sem }
}

/// One method x task cell.
#[derive(Debug, Clone, Serialize)]
pub struct Cell {
    /// Task.
    pub task: String,
    /// ID or OOD.
    pub split: Split,
    /// Successes.
    pub k: u32,
    /// Rollouts.
    pub n: u32,
    /// k / n.
    pub rate: f64,
    /// Wilson 95 % interval with this cell's n.
    pub wilson: Interval,
    /// Human score: mean and SEM of the rollout-level human means.
    pub human: MeanSem,
    /// VLM score: mean and SEM of the rollout-level VLM means.
    pub vlm: MeanSem,
}

/// The average of a method's per-task rates over one split.
#[derive(Debug, Clone, Serialize)]
pub struct SplitAverage {
    /// Tasks averaged.
    pub tasks: usize,
    /// Successes over those tasks.
    pub k: u32,
    /// Rollouts over those tasks.
    pub n: u32,
    /// Mean of the per-task rates.
    pub rate: f64,
}

/// A method's pooled proportion over all its rollouts.
#[derive(Debug, Clone, Serialize)]
pub struct Pooled {
    /// Successes.
    pub k: u32,
    /// Rollouts.
    pub n: u32,
    /// k / n.
    pub rate: f64,
    /// Wilson 95 % interval with the pooled n.
    pub wilson: Interval,
}

/// Everything about one method.
#[derive(Debug, Clone, Serialize)]
pub struct MethodSummary {
    /// Method name.
    pub method: String,
    /// Its cells, in task order (tasks it was not run on are absent).
    pub cells: Vec<Cell>,
    /// Over its ID tasks; `None` without any.
    pub id_average: Option<SplitAverage>,
    /// Over its OOD tasks; `None` without any.
    pub ood_average: Option<SplitAverage>,
    /// Over all its rollouts.
    pub pooled: Pooled,
}

impl MethodSummary {
    /// The cell for a task, if the method was run on it.
    pub fn cell(&self, task: &str) -> Option<&Cell> {
        self.cells.iter().find(|c| c.task == task)
    }
}

/// Human-VLM agreement in one category (task).
#[derive(Debug, Clone, Serialize)]
pub struct Agreement {
    /// Task.
    pub task: String,
    /// ID or OOD.
    pub split: Split,
    /// Methods averaged.
    pub methods: usize,
    /// (1/methods) sum |human mean - VLM mean|, in rating points.
    pub mae: f64,
}

/// A task and its split, in first-appearance order.
#[derive(Debug, Clone, Serialize)]
pub struct TaskInfo {
    /// Task.
    pub task: String,
    /// ID or OOD.
    pub split: Split,
}

/// The full evaluation of a ratings file.
#[derive(Debug, Clone, Serialize)]
pub struct Evaluation {
    /// Tasks in first-appearance order.
    pub tasks: Vec<TaskInfo>,
    /// Methods in first-appearance order.
    pub methods: Vec<MethodSummary>,
    /// Human-VLM MAE per category (task).
    pub agreement: Vec<Agreement>,
    /// Every rollout's composite and label, in input order.
    pub rollouts: Vec<RolloutScore>,
}

impl Evaluation {
    /// The summary of a method by name.
    pub fn method(&self, name: &str) -> Option<&MethodSummary> {
        self.methods.iter().find(|m| m.method == name)
    }

    /// Notes on a design that is not the paper's balanced one (cells missing or of unequal n).
    pub fn balance_warnings(&self) -> Vec<String> {
        let mut out = Vec::new();
        let mut sizes: Vec<u32> = self.methods.iter().flat_map(|m| m.cells.iter().map(|c| c.n)).collect();
        sizes.sort_unstable();
        sizes.dedup();
        if sizes.len() > 1 {
            out.push(format!("cells have unequal sizes {sizes:?}; ID/OOD averages are means of per-task rates, not k/n"));
        }
        for m in &self.methods {
            for t in &self.tasks {
                if m.cell(&t.task).is_none() {
                    out.push(format!("method {} has no rollouts on task {:?}; its averages leave it out", m.method, t.task));
                }
            }
        }
        out
    }
}

fn first_appearance<'a>(items: impl Iterator<Item = &'a str>) -> Vec<&'a str> {
    let mut seen = Vec::new();
    for item in items {
        if !seen.contains(&item) {
            seen.push(item);
        }
    }
    seen
}

fn split_average(cells: &[Cell], split: Split) -> Option<SplitAverage> {
    let of: Vec<&Cell> = cells.iter().filter(|c| c.split == split).collect();
    (!of.is_empty()).then(|| SplitAverage {
        tasks: of.len(),
        k: of.iter().map(|c| c.k).sum(),
        n: of.iter().map(|c| c.n).sum(),
        rate: of.iter().map(|c| c.rate).sum::<f64>() / of.len() as f64,
    })
}

/// Scores every rollout and aggregates them the paper's way. The rollouts must have
/// passed [`crate::input::parse`] (one split per task, non-empty).
pub fn evaluate(rollouts: &[Rollout]) -> Evaluation {
    let task_names = first_appearance(rollouts.iter().map(|r| r.task.as_str()));
    let split_of: HashMap<&str, Split> = rollouts.iter().map(|r| (r.task.as_str(), r.split)).collect();
    let tasks: Vec<TaskInfo> = task_names.iter().map(|t| TaskInfo { task: t.to_string(), split: split_of[t] }).collect();
    let method_names = first_appearance(rollouts.iter().map(|r| r.method.as_str()));

    let mut by_cell: HashMap<(&str, &str), Vec<&Rollout>> = HashMap::new();
    for r in rollouts {
        by_cell.entry((r.method.as_str(), r.task.as_str())).or_default().push(r);
    }

    let methods: Vec<MethodSummary> = method_names
        .iter()
        .map(|&method| {
            let cells: Vec<Cell> = tasks
                .iter()
                .filter_map(|t| {
                    let rs = by_cell.get(&(method, t.task.as_str()))?;
                    let n = rs.len() as u32;
                    let k = rs.iter().filter(|r| is_success(r)).count() as u32;
                    let human: Vec<f64> = rs.iter().map(|r| human_mean(r)).collect();
                    let vlm: Vec<f64> = rs.iter().map(|r| vlm_mean(r)).collect();
                    Some(Cell {
                        task: t.task.clone(),
                        split: t.split,
                        k,
                        n,
                        rate: f64::from(k) / f64::from(n),
                        wilson: wilson(k, n, Z95)?,
                        human: mean_sem(&human),
                        vlm: mean_sem(&vlm),
                    })
                })
                .collect();
            let k = cells.iter().map(|c| c.k).sum();
            let n = cells.iter().map(|c| c.n).sum();
            MethodSummary {
                method: method.to_string(),
                id_average: split_average(&cells, Split::Id),
                ood_average: split_average(&cells, Split::Ood),
                pooled: Pooled {
                    k,
                    n,
                    rate: f64::from(k) / f64::from(n),
                    wilson: wilson(k, n, Z95).unwrap_or(Interval { lo: 0.0, hi: 1.0 }),
                },
                cells,
            }
        })
        .collect();

    let agreement = tasks
        .iter()
        .filter_map(|t| {
            let diffs: Vec<f64> = methods.iter().filter_map(|m| m.cell(&t.task)).map(|c| (c.human.mean - c.vlm.mean).abs()).collect();
            (!diffs.is_empty()).then(|| Agreement {
                task: t.task.clone(),
                split: t.split,
                methods: diffs.len(),
                mae: diffs.iter().sum::<f64>() / diffs.len() as f64,
            })
        })
        .collect();

    let rollouts = rollouts
        .iter()
        .map(|r| RolloutScore {
            rollout_id: r.id.clone(),
            method: r.method.clone(),
            task: r.task.clone(),
            split: r.split,
            human_mean: human_mean(r),
            vlm_mean: vlm_mean(r),
            composite: composite(r),
            success: is_success(r),
        })
        .collect();

    Evaluation { tasks, methods, agreement, rollouts }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rollout(id: &str, method: &str, task: &str, split: Split, human: [u8; 5], vlm: [u8; 3]) -> Rollout {
        Rollout { id: id.into(), method: method.into(), task: task.into(), split, human, vlm, line: 0 }
    }

    fn round(x: f64, places: i32) -> f64 {
        let f = 10f64.powi(places);
        (x * f).round() / f
    }

    #[test]
    fn wilson_35_of_100_matches_the_doc_to_6_decimals() {
        let i = wilson(35, 100, Z95).unwrap();
        assert_eq!((round(i.lo, 6), round(i.hi, 6)), (0.263642, 0.447456), "{i:?}");
    }

    #[test]
    fn wilson_independent_values() {
        // Independent values: the p where the score statistic (k/n - p)^2 = z^2 p(1-p)/n, by
        // bisection in 50-digit decimals (not the closed form used here):
        // 15/20 -> [0.531299, 0.888138]; 0/20 -> [0, 0.161125]; 20/20 -> [0.838875, 1].
        let i = wilson(15, 20, Z95).unwrap();
        assert_eq!((round(i.lo, 6), round(i.hi, 6)), (0.531299, 0.888138));
        let i = wilson(0, 20, Z95).unwrap();
        assert_eq!((i.lo, round(i.hi, 6)), (0.0, 0.161125));
        let i = wilson(20, 20, Z95).unwrap();
        assert_eq!((round(i.lo, 6), i.hi), (0.838875, 1.0));
        assert!(wilson(1, 0, Z95).is_none() && wilson(3, 2, Z95).is_none());
    }

    #[test]
    fn composite_weighs_each_rating_one_eighth() {
        let r = rollout("a", "M", "t", Split::Id, [5, 5, 5, 5, 5], [1, 1, 1]);
        assert_eq!(composite(&r), 3.5); // (25 + 3) / 8
        assert_eq!(composite(&r), 5.0 / 8.0 * 5.0 + 3.0 / 8.0 * 1.0);
    }

    #[test]
    fn the_success_boundary_is_exact() {
        // Sum 24: s = 3 exactly, a success; sum 23: s = 2.875, a failure.
        let at = rollout("a", "M", "t", Split::Id, [3, 3, 3, 3, 3], [3, 3, 3]);
        let below = rollout("b", "M", "t", Split::Id, [3, 3, 3, 3, 2], [3, 3, 3]);
        // Human mean 2.8, VLM mean 10/3 (not exact in binary): 0.625 * 2.8 + 0.375 * 10/3 = 3.
        let thirds = rollout("c", "M", "t", Split::Id, [3, 3, 3, 3, 2], [4, 3, 3]);
        assert!(is_success(&at) && !is_success(&below) && is_success(&thirds));
        assert!((composite(&thirds) - 3.0).abs() < 1e-12);
    }

    #[test]
    fn labels_come_from_each_rollout_not_from_the_cell_mean() {
        // Two rollouts with composites 4.0 and 2.0: mean 3.0, but one success out of two.
        let rs =
            [rollout("a", "M", "t", Split::Id, [4, 4, 4, 4, 4], [4, 4, 4]), rollout("b", "M", "t", Split::Id, [2, 2, 2, 2, 2], [2, 2, 2])];
        let e = evaluate(&rs);
        let c = &e.methods[0].cells[0];
        assert_eq!((c.k, c.n, c.rate), (1, 2, 0.5));
    }

    #[test]
    fn averages_pool_and_mae() {
        let mut rs = Vec::new();
        // M: ID task a 1/2, ID task b 3/3, OOD task c 0/2. N: only task a, 2/2.
        let win = [4, 4, 4, 4, 4];
        let lose = [1, 1, 1, 1, 1];
        for (i, (method, task, split, human, vlm)) in [
            ("M", "a", Split::Id, win, [5, 5, 5]),
            ("M", "a", Split::Id, lose, [1, 1, 1]),
            ("M", "b", Split::Id, win, [4, 4, 4]),
            ("M", "b", Split::Id, win, [4, 4, 4]),
            ("M", "b", Split::Id, win, [4, 4, 4]),
            ("M", "c", Split::Ood, lose, [2, 2, 2]),
            ("M", "c", Split::Ood, lose, [2, 2, 2]),
            ("N", "a", Split::Id, win, [3, 3, 3]),
            ("N", "a", Split::Id, win, [3, 3, 3]),
        ]
        .into_iter()
        .enumerate()
        {
            rs.push(rollout(&i.to_string(), method, task, split, human, vlm));
        }
        let e = evaluate(&rs);
        let m = e.method("M").unwrap();
        let id = m.id_average.as_ref().unwrap();
        // The mean of the task rates (0.5 + 1) / 2, not k / n = 4/5.
        assert_eq!((id.tasks, id.k, id.n, id.rate), (2, 4, 5, 0.75));
        let ood = m.ood_average.as_ref().unwrap();
        assert_eq!((ood.k, ood.n, ood.rate), (0, 2, 0.0));
        assert_eq!((m.pooled.k, m.pooled.n), (4, 7));
        let n = e.method("N").unwrap();
        assert!(n.ood_average.is_none());
        // Task a: M human mean 2.5, VLM 3 -> 0.5; N human 4, VLM 3 -> 1. MAE 0.75 over 2 methods.
        let a = &e.agreement[0];
        assert_eq!((a.task.as_str(), a.methods, a.mae), ("a", 2, 0.75));
        // Task c: only M, |1 - 2| = 1.
        assert_eq!((e.agreement[2].methods, e.agreement[2].mae), (1, 1.0));
        // SEM of task b's human means (4, 4, 4) is 0; of task a's (4, 1) is 1.5.
        assert_eq!(m.cells[1].human.sem, Some(0.0));
        assert!((m.cells[0].human.sem.unwrap() - 1.5).abs() < 1e-12);
        // Cells of 2 and 3 rollouts; N lacks b and c.
        assert_eq!(e.balance_warnings().len(), 3, "{:?}", e.balance_warnings());
    }
}
