//! A schedule chosen from measured costs: how many workers, how many intra-op
//! threads each, and whether batching pays, measured at warm-up on this
//! machine instead of fixed knobs.
//!
//! For every candidate configuration (workers x intra-op threads that fit the
//! cores: 1 x N, N x 1, 2 x N/2), [`measure()`] loads its pipelines, and runs
//! each batch bucket on all of its workers at once for a slice of the
//! measurement budget, recording the median wall time of one batch and the
//! CPU time per item. [`choose`] then picks the configuration with the most
//! throughput at the latency target (see [`Measured::capacity_rps`]); the
//! workers run it with [`BatchPolicy::Measured`](crate::batching::BatchPolicy)
//! ([`batching::batch_to_run`] decides each batch),
//! seeded with its measured table.

use std::time::Duration;

use crate::batching;

mod measure;

pub(crate) use measure::warm_up_failed;
pub use measure::{SchedulePlan, measure, measure_preprocess, process_cpu_time, resident_bytes, thread_cpu_time};

/// CPU a request costs the server in gRPC and HTTP/2, decoding the request
/// and building the reply, beside its preprocessing (which depends on the
/// package and is measured at warm-up, [`measure_preprocess`]). The server
/// measures it at start-up ([`SchedulePlan::transport`]); this is the
/// fallback where it cannot (TLS, a token, not Linux). An estimate,
/// from the server process's CPU in `scripts/bench-peer.sh`: `tiny` at 8
/// clients on loopback took 0.338 CPU-ms per request, of which about 0.06
/// inference and 0.05 preprocessing (its stage time as served): about 0.23 ms.
pub const TRANSPORT_CPU_PER_REQUEST: Duration = Duration::from_micros(230);

/// CPU each request costs the server outside inference, as the capacity
/// estimate counts it. It stops a configuration that only computes faster
/// from winning where serving, not compute, bounds throughput (on `tiny`, a
/// second worker only adds contention), and it grows with the package's
/// cameras: on the 2-core box, preprocessing `small`'s 224x224 frame took
/// 0.19 ms at warm-up, `tiny`'s 0.03 ms.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ServingCpu {
    /// The package's preprocessing of one observation, measured at warm-up.
    pub preprocess: Duration,
    /// Transport, decoding and reply: [`SchedulePlan::transport`], else
    /// [`TRANSPORT_CPU_PER_REQUEST`].
    pub transport: Duration,
    /// Whether `transport` was measured (else it is the estimate).
    pub transport_measured: bool,
}

impl ServingCpu {
    /// The whole per-request figure.
    pub fn per_request(&self) -> Duration {
        self.preprocess + self.transport
    }
}

/// Configurations whose capacity is within this fraction of the best count as
/// equal (measurement noise), and so do those whose capacity ranges overlap
/// the best one's less this fraction ([`choose_with`]). Narrow on purpose: with 10 %,
/// `small` on 2 cores (1x2 measured at 0.88 to 0.92 of 2x1's capacity)
/// flipped between the two from one start to the next, when a tie went to
/// the faster single request. A single request's latency is chosen with
/// `latency_target` instead: a candidate whose single batch runs past it is
/// not a candidate.
pub const TIE: f64 = 0.03;

/// Among configurations tied on capacity, single-request times within this
/// fraction of the fastest count as equal (measurement noise); the fewest
/// threads, then the fewest workers, win among them.
pub const SINGLE_TIE: f64 = 0.10;

/// A configuration of the worker pool.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Candidate {
    /// Owner threads, each with its own pipeline.
    pub workers: usize,
    /// Intra-op threads of each worker's sessions.
    pub intra_threads: usize,
}

/// The candidates for `cores` cores: 1 x N, N x 1, 2 x N/2 and 1 x 1, without
/// repeats. 1 x 1 is for a serving-bound model: it computes as fast as it
/// needs on one thread and leaves the other cores to the gRPC threads (on
/// `tiny`, 2 cores: 2410 req/s at 1 client against 2220 for 2 x 1, and the
/// same at 8 clients, 5675 against 5802).
pub fn candidates(cores: usize) -> Vec<Candidate> {
    let n = cores.max(1);
    let mut out: Vec<Candidate> = Vec::new();
    for (workers, intra_threads) in [(1, n), (n, 1), (2, n / 2), (1, 1)] {
        let c = Candidate { workers, intra_threads };
        if workers >= 1 && intra_threads >= 1 && workers * intra_threads <= n && !out.contains(&c) {
            out.push(c);
        }
    }
    out
}

/// One bucket of one candidate, measured with all its workers running it at once.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BucketCost {
    /// Batch size.
    pub batch: usize,
    /// Median wall time of one batch on one worker.
    pub run: Duration,
    /// Process CPU time per item while measuring (`None` where it cannot be read).
    pub cpu_per_item: Option<Duration>,
}

/// What was measured for one candidate.
#[derive(Debug, Clone, PartialEq)]
pub struct Measured {
    /// The configuration.
    pub candidate: Candidate,
    /// Each bucket, ascending.
    pub buckets: Vec<BucketCost>,
    /// How much the process's resident memory grew while this candidate's
    /// pipelines loaded and ran their first batches, bytes (`None` off
    /// Linux): what keeping its sessions costs, roughly (the first candidate
    /// loaded also pays the runtime's one-time allocations).
    pub memory: Option<u64>,
    /// Each measuring round's own bucket costs (`buckets` holds their
    /// medians): the spread that tells a measured difference from noise
    /// ([`choose_with`]). Empty where only one table is known.
    pub rounds: Vec<Vec<BucketCost>>,
}

impl Measured {
    /// The bucket table, as the cost model and [`batch_to_run`] take it.
    pub fn costs(&self) -> Vec<(usize, Duration)> {
        self.buckets.iter().map(|b| (b.batch, b.run)).collect()
    }

    /// The largest batch the measured policy runs when a full queue of that
    /// many jobs without deadlines waits: 1 when batching does not pay.
    pub fn batches_up_to(&self) -> usize {
        batching::batches_up_to(&self.costs())
    }

    /// Requests per second this configuration sustains with batches no
    /// longer than `latency_target`, over the batch sizes the measured policy
    /// runs: the smaller of what its workers compute (`workers * B / run(B)`)
    /// and what the cores give when each request also costs `serving` of CPU
    /// outside inference ([`ServingCpu::per_request`]): `cores / (cpu per
    /// item + serving)`.
    pub fn capacity_rps(&self, cores: usize, latency_target: Duration, serving: Duration) -> f64 {
        capacity_up_to(self.candidate, &self.buckets, self.batches_up_to(), cores, latency_target, serving)
    }

    /// The lowest and highest of [`Measured::capacity_rps`] over the median
    /// table and each measuring round's own, each also with its batches
    /// [`BATCHING_MARGIN`] cheaper and dearer: where batching pays only at the
    /// margin, whether the capacity counts it is noise too.
    pub fn capacity_range(&self, cores: usize, latency_target: Duration, serving: Duration) -> (f64, f64) {
        let median = self.capacity_rps(cores, latency_target, serving);
        std::iter::once(&self.buckets)
            .chain(&self.rounds)
            .flat_map(|table| {
                [1.0 - BATCHING_MARGIN, 1.0, 1.0 + BATCHING_MARGIN].map(|scale| {
                    let costs: Vec<(usize, Duration)> =
                        table.iter().map(|b| (b.batch, if b.batch > 1 { b.run.mul_f64(scale) } else { b.run })).collect();
                    capacity_up_to(self.candidate, table, batching::batches_up_to(&costs), cores, latency_target, serving)
                })
            })
            .fold((median, median), |(lo, hi), c| (lo.min(c), hi.max(c)))
    }

    /// One batch of one request (bucket 1).
    pub fn single(&self) -> Duration {
        self.buckets.first().map_or(Duration::MAX, |b| b.run)
    }

    /// The fastest and slowest single request over the measuring rounds
    /// (the median's where no rounds are kept).
    pub fn single_range(&self) -> (Duration, Duration) {
        let median = self.single();
        self.rounds
            .iter()
            .filter_map(|round| round.first().filter(|b| b.batch == 1).map(|b| b.run))
            .fold((median, median), |(lo, hi), r| (lo.min(r), hi.max(r)))
    }
}

/// How far a batch's measured cost may be off before the choice of whether
/// batching pays stands ([`Measured::capacity_range`]): on `tiny`, 2 cores,
/// batches of 4 and 8 came within a few per cent of one request after
/// another, and counting them or not moved a capacity by about 10 %.
pub const BATCHING_MARGIN: f64 = 0.10;

/// The capacity of one bucket table over its batches up to `up_to`.
fn capacity_up_to(
    candidate: Candidate,
    buckets: &[BucketCost],
    up_to: usize,
    cores: usize,
    latency_target: Duration,
    serving: Duration,
) -> f64 {
    let w = candidate.workers as f64;
    buckets
        .iter()
        .filter(|b| b.batch <= up_to && (b.batch == 1 || b.run <= latency_target) && !b.run.is_zero())
        .map(|b| {
            let compute = w * b.batch as f64 / b.run.as_secs_f64();
            let cpu = b.cpu_per_item.unwrap_or(b.run.mul_f64(candidate.intra_threads as f64 / b.batch as f64));
            let cores_bound = cores.max(1) as f64 / (cpu + serving).as_secs_f64();
            compute.min(cores_bound)
        })
        .fold(0.0, f64::max)
}

/// The index of the configuration to run without a latency path:
/// [`choose_with`] for a server that keeps one set of sessions.
pub fn choose(measured: &[Measured], cores: usize, latency_target: Duration, serving: Duration) -> usize {
    choose_with(measured, cores, latency_target, serving, false)
}

/// The index of the configuration to run: the most capacity at
/// `latency_target` with `serving` CPU per request
/// ([`Measured::capacity_rps`]). Tied with it: those within [`TIE`] of it,
/// and those whose [`Measured::capacity_range`] reaches the low end of its
/// range less [`TIE`] (a difference inside the measurement's own spread is noise:
/// `tiny`'s three candidates, all bound by the serving CPU, came out in a
/// different order from one start to the next). Among the tied, the fastest
/// single request, again counting a single request tied when its fastest
/// round is within [`SINGLE_TIE`] of the fastest one's slowest; then the
/// fewest threads; then the fewest workers (one set of sessions), or with
/// `latency_path` the most workers: a candidate beside which the all-core
/// set would be kept ([`latency_candidate`]) answers a single request at
/// that set's speed, and its workers run side by side under load (`small`:
/// 2 x 1 with the 1 x 2 set, rather than 1 x 2 alone). Never the capacity
/// again: inside a tie its order is the noise. When no candidate runs a
/// single request within the target, the fastest one.
pub fn choose_with(measured: &[Measured], cores: usize, latency_target: Duration, serving: Duration, latency_path: bool) -> usize {
    let feasible: Vec<usize> = (0..measured.len()).filter(|&i| measured[i].single() <= latency_target).collect();
    if feasible.is_empty() {
        return (0..measured.len()).min_by_key(|&i| measured[i].single()).unwrap_or(0);
    }
    let capacity = |i: usize| measured[i].capacity_rps(cores, latency_target, serving);
    let range = |i: usize| measured[i].capacity_range(cores, latency_target, serving);
    let best = feasible.iter().copied().max_by(|&a, &b| capacity(a).total_cmp(&capacity(b))).unwrap_or(0);
    let (best_worst, _) = range(best);
    let tied: Vec<usize> =
        feasible.into_iter().filter(|&i| capacity(i) >= capacity(best) * (1.0 - TIE) || range(i).1 >= best_worst * (1.0 - TIE)).collect();
    // Where a single request would run: the all-core set's, when kept beside `i`.
    let answers_single = |i: usize| {
        let lane = if latency_path { latency_candidate(measured, i, cores) } else { None };
        &measured[lane.unwrap_or(i)]
    };
    let single_range = |i: usize| answers_single(i).single_range();
    let single = |i: usize| answers_single(i).single();
    let fastest = tied.iter().copied().min_by_key(|&i| single(i)).unwrap_or(best);
    let fastest_slowest = single_range(fastest).1.max(single(fastest));
    tied.into_iter()
        .filter(|&i| {
            single(i) <= single(fastest).mul_f64(1.0 + SINGLE_TIE) || single_range(i).0 <= fastest_slowest.mul_f64(1.0 + SINGLE_TIE)
        })
        .min_by_key(|&i| {
            let c = measured[i].candidate;
            let workers = if latency_path { usize::MAX - c.workers } else { c.workers };
            (c.workers * c.intra_threads, workers, single(i))
        })
        .unwrap_or(0)
}

/// A latency set counts as faster than the chosen workers only when its
/// single request is at least this fraction faster (measurement noise): on
/// `small`, 2 cores, 3.4 against 5.7 ms; on `tiny` 1 x 2 is the slower one.
pub const LATENCY_PAYS: f64 = 0.10;

/// The candidate to keep warm beside `chosen` as the latency path
/// ([`crate::path`]): one worker on every core's thread (`1 x cores`), when it
/// is not the chosen one and its single request beats the chosen one's by
/// more than [`LATENCY_PAYS`]. `None`: one set serves every load.
///
/// The singles compared are each candidate's fastest round
/// ([`Measured::single_range`]), not the median: a disturbance only ever
/// slows a run, and it slows a set that needs every core at once the most.
/// On a 2-core VM, `small`'s 1 x 2 once ran no faster than one thread in
/// two of its three rounds (B1 8.05 ms at 14.9 CPU-ms, against 4.8-6.4 ms in
/// most other starts) and the median dropped the latency path for the server's
/// lifetime; the dispatcher still takes the path only where its measured
/// cost wins ([`crate::path::choose_path`]).
pub fn latency_candidate(measured: &[Measured], chosen: usize, cores: usize) -> Option<usize> {
    let all_cores = Candidate { workers: 1, intra_threads: cores.max(1) };
    let i = measured.iter().position(|m| m.candidate == all_cores)?;
    let fastest = |i: usize| measured.get(i).map_or(Duration::MAX, |m| m.single_range().0);
    (i != chosen && !fastest(i).is_zero() && fastest(i) < fastest(chosen).mul_f64(1.0 - LATENCY_PAYS)).then_some(i)
}

/// What the warm-up measured and chose.
#[derive(Debug, Clone, PartialEq)]
pub struct Schedule {
    /// Every candidate measured, in order.
    pub measured: Vec<Measured>,
    /// Index of the one running.
    pub chosen: usize,
    /// Index of the candidate kept warm as the latency path, when one is
    /// ([`latency_candidate`]; `None` also when [`SchedulePlan::latency_path`] is off).
    pub latency: Option<usize>,
    /// Cores the choice was made for.
    pub cores: usize,
    /// The latency target.
    pub latency_target: Duration,
    /// CPU per request outside inference the capacities count.
    pub serving: ServingCpu,
    /// Wall time of the whole measurement (loading included).
    pub took: Duration,
}

impl Schedule {
    /// The configuration running.
    pub fn chosen(&self) -> &Measured {
        &self.measured[self.chosen]
    }

    /// Candidate `i`'s estimated capacity ([`Measured::capacity_rps`]).
    pub fn capacity_rps(&self, i: usize) -> f64 {
        self.measured.get(i).map_or(0.0, |m| m.capacity_rps(self.cores, self.latency_target, self.serving.per_request()))
    }

    /// The measured table, one line per candidate, for the start-up log,
    /// then the serving CPU the capacities count.
    pub fn table(&self) -> String {
        let mut out = String::new();
        for (i, m) in self.measured.iter().enumerate() {
            let c = m.candidate;
            let mark = match (i == self.chosen, Some(i) == self.latency) {
                (true, _) => "*",
                (false, true) => "L",
                _ => " ",
            };
            let runs: Vec<String> = m
                .buckets
                .iter()
                .map(|b| {
                    let cpu = b.cpu_per_item.map_or_else(|| "?".to_owned(), |d| format!("{:.2}", d.as_secs_f64() * 1e3));
                    format!("B{}={:.2}ms (cpu/item {cpu}ms)", b.batch, b.run.as_secs_f64() * 1e3)
                })
                .collect();
            let memory = m.memory.map_or_else(|| "?".to_owned(), |b| format!("{:.0}", b as f64 / (1u64 << 20) as f64));
            let (lo, hi) = m.capacity_range(self.cores, self.latency_target, self.serving.per_request());
            out.push_str(&format!(
                "{mark} {}x{}: capacity {:.0}/s (range {lo:.0}-{hi:.0}), batches up to {}, memory +{memory} MiB; {}\n",
                c.workers,
                c.intra_threads,
                self.capacity_rps(i),
                m.batches_up_to(),
                runs.join(", ")
            ));
        }
        let ms = |d: Duration| d.as_secs_f64() * 1e3;
        out.push_str(&format!(
            "  serving cpu/request {:.2}ms (preprocess {:.2}ms measured, transport {:.2}ms {})\n",
            ms(self.serving.per_request()),
            ms(self.serving.preprocess),
            ms(self.serving.transport),
            if self.serving.transport_measured { "measured" } else { "estimated" }
        ));
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The serving CPU per request the tables below were reasoned with.
    const SERVING: Duration = Duration::from_micros(250);

    fn ms(v: f64) -> Duration {
        Duration::from_secs_f64(v / 1e3)
    }

    /// A candidate whose bucket `b` takes `run(b)` ms and `cpu(b)` ms of CPU per item.
    fn cand(workers: usize, intra_threads: usize, run: impl Fn(usize) -> f64, cpu: impl Fn(usize) -> f64) -> Measured {
        let buckets = [1, 2, 4, 8].iter().map(|&b| BucketCost { batch: b, run: ms(run(b)), cpu_per_item: Some(ms(cpu(b))) }).collect();
        Measured { candidate: Candidate { workers, intra_threads }, buckets, memory: None, rounds: Vec::new() }
    }

    #[test]
    fn candidates_fit_the_cores() {
        let c = |w, t| Candidate { workers: w, intra_threads: t };
        assert_eq!(candidates(1), vec![c(1, 1)]);
        assert_eq!(candidates(2), vec![c(1, 2), c(2, 1), c(1, 1)]);
        assert_eq!(candidates(8), vec![c(1, 8), c(8, 1), c(2, 4), c(1, 1)]);
        assert_eq!(candidates(3), vec![c(1, 3), c(3, 1), c(2, 1), c(1, 1)]);
    }

    #[test]
    fn a_compute_bound_model_takes_a_worker_per_core_and_does_not_batch() {
        // `small` on 2 cores, as measured on the shared CPU: one worker on two
        // threads runs an item in 6 ms but burns 10 ms of CPU on it (the
        // threads wait on each other); two single-threaded workers take 8 ms
        // each, side by side. Cost linear in the batch.
        let one_by_two = cand(1, 2, |b| 6.0 * b as f64, |_| 10.0);
        let two_by_one = cand(2, 1, |b| 8.0 * b as f64, |_| 8.0);
        let all = [one_by_two, two_by_one];
        assert_eq!(all[0].batches_up_to(), 1);
        let target = ms(50.0);
        // 1x2: min(1/6 ms, 2/10.25 ms) = 167/s; 2x1: min(2/8 ms, 2/8.25 ms) = 242/s.
        assert!((all[0].capacity_rps(2, target, SERVING) - 166.7).abs() < 1.0, "{}", all[0].capacity_rps(2, target, SERVING));
        assert!((all[1].capacity_rps(2, target, SERVING) - 242.4).abs() < 1.0, "{}", all[1].capacity_rps(2, target, SERVING));
        assert_eq!(choose(&all, 2, target, SERVING), 1);
    }

    #[test]
    fn a_serving_bound_model_keeps_one_worker() {
        // `tiny`: compute is a fraction of the serving CPU, so although two
        // workers compute twice as fast, both fit the cores alike: 2 / (0.18
        // + 0.25) ms = 4651/s against 2 / (0.15 + 0.25) ms = 5000/s, within
        // the tie, where the faster single request wins.
        let one_by_two = cand(1, 2, |b| 0.15 + 0.05 * b as f64, |_| 0.15);
        let two_by_one = cand(2, 1, |b| 0.2 + 0.05 * b as f64, |_| 0.18);
        let all = [two_by_one, one_by_two];
        assert!(all[0].capacity_rps(2, ms(50.0), SERVING) < all[1].capacity_rps(2, ms(50.0), SERVING));
        assert_eq!(choose(&all, 2, ms(50.0), SERVING), 1);
        // Given the same single-request time, the fewer workers.
        let same = [cand(2, 1, |b| 0.15 * b as f64, |_| 0.15), cand(1, 2, |b| 0.15 * b as f64, |_| 0.15)];
        assert_eq!(choose(&same, 2, ms(50.0), SERVING), 1);
    }

    #[test]
    fn a_serving_bound_model_with_an_equal_single_request_takes_one_thread() {
        // `tiny` on 2 cores as warm-up measured it (B1, CPU per item, ms):
        // 1x2 0.09/0.12, 2x1 0.06/0.07, 1x1 0.062/0.065. All are bound by the
        // cores' serving CPU (about 6200-6500/s, within the tie); 1x2's single
        // request is 50 % slower, 2x1's and 1x1's are equal within noise, and
        // 1x1 needs one thread.
        let all = [
            cand(1, 2, |b| 0.09 + 0.03 * (b as f64 - 1.0), |_| 0.12),
            cand(2, 1, |b| 0.06 + 0.03 * (b as f64 - 1.0), |_| 0.07),
            cand(1, 1, |b| 0.062 + 0.03 * (b as f64 - 1.0), |_| 0.065),
        ];
        assert_eq!(choose(&all, 2, ms(50.0), SERVING), 2);
        // A single request more than SINGLE_TIE slower loses the tie.
        let slower = [all[1].clone(), cand(1, 1, |b| 0.075 + 0.03 * (b as f64 - 1.0), |_| 0.065)];
        assert_eq!(choose(&slower, 2, ms(50.0), SERVING), 0);
    }

    #[test]
    fn costly_preprocessing_leaves_the_cores_to_serving() {
        // 2x1 computes an item in 1.1 ms on each worker, 1x1 in 1.0 ms (CPU
        // alike). With 0.25 ms of serving per request 2x1 wins: min(2/1.1,
        // 2/1.35) = 1481/s against min(1/1.0, 2/1.25) = 1000/s. A package
        // whose frames cost 3 ms to preprocess bounds both by the cores, 2/4.1
        // = 488/s and 2/4.0 = 500/s, a tie that one thread wins.
        let all = [cand(2, 1, |b| 1.1 * b as f64, |_| 1.1), cand(1, 1, |b| 1.0 * b as f64, |_| 1.0)];
        assert!((all[0].capacity_rps(2, ms(50.0), SERVING) - 1481.5).abs() < 0.1);
        assert!((all[1].capacity_rps(2, ms(50.0), SERVING) - 1000.0).abs() < 0.1);
        assert_eq!(choose(&all, 2, ms(50.0), SERVING), 0);
        let costly = ServingCpu { preprocess: ms(2.75), transport: ms(0.25), transport_measured: true };
        assert_eq!(costly.per_request(), ms(3.0));
        assert!((all[0].capacity_rps(2, ms(50.0), costly.per_request()) - 487.8).abs() < 0.1);
        assert!((all[1].capacity_rps(2, ms(50.0), costly.per_request()) - 500.0).abs() < 0.1);
        assert_eq!(choose(&all, 2, ms(50.0), costly.per_request()), 1);
    }

    #[test]
    fn a_gpu_like_table_batches_and_counts_the_batch_in_capacity() {
        // Batch 8 costs 1.2x batch 1: the policy batches up to 8, and the
        // capacity is that of batch 8 (8 / 1.2 ms per worker, CPU permitting).
        let gpu = cand(1, 1, |b| 1.0 + 0.2 * (b as f64 - 1.0) / 7.0, |b| 0.1 / b as f64);
        assert_eq!(gpu.batches_up_to(), 8);
        let cap = gpu.capacity_rps(16, ms(50.0), SERVING);
        assert!((cap - 8.0 / 1.2e-3).abs() < 1.0, "{cap}");
        // A latency target below batch 8's run leaves the smaller batches.
        let cap = gpu.capacity_rps(16, ms(1.1), SERVING);
        assert!((cap - 4.0 / (1.0 + 0.2 * 3.0 / 7.0) * 1e3).abs() < 1.0, "{cap}");
    }

    #[test]
    fn the_most_throughput_wins_unless_the_latency_target_rules_it_out() {
        // `small` on 2 cores, as one warm-up on the quiet host measured it:
        // 1x2 runs one item in 10.74 ms (21.73 ms CPU), 2x1 in 20.10 ms on
        // each worker (18.96 ms CPU). 1x2: min(1/10.74, 2/21.98) = 91.0/s;
        // 2x1: min(2/20.10, 2/19.21) = 99.5/s. 1x2 is at 0.915 of it: inside
        // a 10 % tie (which made the choice flip between starts), outside 3 %.
        let one_by_two = cand(1, 2, |b| 10.74 * b as f64, |_| 21.73);
        let two_by_one = cand(2, 1, |b| 20.10 * b as f64, |_| 18.96);
        let all = [one_by_two, two_by_one];
        assert!((all[0].capacity_rps(2, ms(50.0), SERVING) - 91.0).abs() < 0.1, "{}", all[0].capacity_rps(2, ms(50.0), SERVING));
        assert!((all[1].capacity_rps(2, ms(50.0), SERVING) - 99.5).abs() < 0.1, "{}", all[1].capacity_rps(2, ms(50.0), SERVING));
        assert_eq!(choose(&all, 2, ms(50.0), SERVING), 1, "the most throughput");
        // A target below 2x1's single run (20.1 ms) leaves only 1x2.
        assert_eq!(choose(&all, 2, ms(15.0), SERVING), 0, "the latency target");
        // Within 3 %: a 2x1 at 97/s (2 / 20.62 ms) against 95.2/s is a tie,
        // which the faster single request (1x2, 10.5 ms) wins.
        let near = cand(2, 1, |b| 20.62 * b as f64, |_| 17.8);
        assert!((near.capacity_rps(2, ms(50.0), SERVING) - 97.0).abs() < 0.1, "{}", near.capacity_rps(2, ms(50.0), SERVING));
        let close = [cand(1, 2, |b| 10.5 * b as f64, |_| 19.9), near];
        assert!((close[0].capacity_rps(2, ms(50.0), SERVING) - 95.2).abs() < 0.1, "{}", close[0].capacity_rps(2, ms(50.0), SERVING));
        assert_eq!(choose(&close, 2, ms(50.0), SERVING), 0, "tied: the faster single request");
    }

    #[test]
    fn the_latency_set_is_kept_only_when_its_single_request_is_faster() {
        // `small` on 2 cores (issue #26): 1x2 B1 3.39 ms, chosen 2x1 5.74 ms.
        let small = [cand(1, 2, |b| 3.39 * b as f64, |_| 6.8), cand(2, 1, |b| 5.74 * b as f64, |_| 5.7)];
        assert_eq!(latency_candidate(&small, 1, 2), Some(0));
        // The chosen one is 1 x cores itself: nothing to keep beside it.
        assert_eq!(latency_candidate(&small, 0, 2), None);
        // `tiny`: 1x2 0.09 ms against 1x1's 0.062: slower, not kept; within
        // LATENCY_PAYS, not kept either.
        let tiny = [cand(1, 2, |b| 0.09 * b as f64, |_| 0.12), cand(1, 1, |b| 0.062 * b as f64, |_| 0.065)];
        assert_eq!(latency_candidate(&tiny, 1, 2), None);
        let near = [cand(1, 2, |b| 5.3 * b as f64, |_| 10.0), cand(2, 1, |b| 5.74 * b as f64, |_| 5.7)];
        assert_eq!(latency_candidate(&near, 1, 2), None);
        // No 1 x cores candidate measured (1 core: 1x1 is all there is).
        assert_eq!(latency_candidate(&small[1..], 0, 2), None);
    }

    #[test]
    fn the_latency_set_is_judged_on_its_fastest_round_not_a_disturbed_median() {
        // `small` on a 2-core VM: 1x2 ran as slowly as one thread in two of
        // three rounds (8.05 ms), 4.9 ms in the other; 2x1's rounds agreed.
        let worker = with_rounds(cand(2, 1, |b| 8.23 * b as f64, |_| 7.9), [1.0, 0.98, 1.02]);
        let disturbed = with_rounds(cand(1, 2, |b| 8.05 * b as f64, |_| 14.9), [1.0, 4.9 / 8.05, 1.01]);
        assert_eq!(latency_candidate(&[disturbed.clone(), worker.clone()], 1, 2), Some(0), "4.9 ms is 40 % under 8.07 ms");
        // Every round as slow: nothing to gain, not kept.
        let slow = with_rounds(cand(1, 2, |b| 8.05 * b as f64, |_| 14.9), [1.0, 0.99, 1.01]);
        assert_eq!(latency_candidate(&[slow, worker.clone()], 1, 2), None);
        // The chosen set's own fastest round counts too: a 1x2 round 9 %
        // under the workers' fastest (7.4 ms against 8.07) is within LATENCY_PAYS.
        let near = with_rounds(cand(1, 2, |b| 8.05 * b as f64, |_| 14.9), [1.0, 7.35 / 8.05, 1.01]);
        assert_eq!(latency_candidate(&[near, worker], 1, 2), None);
    }

    /// `m` measured in three rounds, each bucket's run and CPU scaled by
    /// `factors` in turn (the table itself is the unscaled median).
    fn with_rounds(mut m: Measured, factors: [f64; 3]) -> Measured {
        m.rounds = factors
            .iter()
            .map(|&f| {
                m.buckets
                    .iter()
                    .map(|b| BucketCost { run: b.run.mul_f64(f), cpu_per_item: b.cpu_per_item.map(|c| c.mul_f64(f)), ..*b })
                    .collect()
            })
            .collect();
        m
    }

    #[test]
    fn a_difference_inside_the_rounds_spread_is_a_tie_that_one_thread_wins() {
        // `tiny`'s kind: every candidate bound by the serving CPU, 2x1's
        // median capacity 2 / (0.05 + 0.10) ms = 13.3k/s, 1x1's 2 / (0.065 +
        // 0.10) = 12.1k/s: 9 % apart, outside TIE.
        let serving = ms(0.10);
        let two = cand(2, 1, |b| 0.06 * b as f64, |_| 0.05);
        let one = cand(1, 1, |b| 0.06 * b as f64, |_| 0.065);
        let (c2, c1) = (two.capacity_rps(2, ms(50.0), serving), one.capacity_rps(2, ms(50.0), serving));
        assert!((c2 - 13333.3).abs() < 1.0 && (c1 - 12121.2).abs() < 1.0, "{c2} {c1}");
        // Measured alone (no spread known), the difference counts: 2x1.
        assert_eq!(choose(&[two.clone(), one.clone()], 2, ms(50.0), serving), 0);
        // Rounds 20 % apart: 1x1's best round (CPU 0.052 ms: 13.1k/s) is above
        // 2x1's worst (0.06 ms: 12.5k/s), a tie, and one thread wins it.
        let spread = [two.clone(), with_rounds(one.clone(), [1.0, 0.8, 1.1])];
        let (lo, hi) = spread[1].capacity_range(2, ms(50.0), serving);
        assert!(hi > 13000.0 && lo < 12000.0, "{lo} {hi}");
        let spread = [with_rounds(two.clone(), [1.0, 1.2, 0.95]), spread[1].clone()];
        assert_eq!(choose(&spread, 2, ms(50.0), serving), 1);
        // Tight rounds (1 % apart) keep the difference: 2x1.
        let tight = [with_rounds(two, [1.0, 1.01, 0.99]), with_rounds(one, [1.0, 1.01, 0.99])];
        assert_eq!(choose(&tight, 2, ms(50.0), serving), 0);
    }

    #[test]
    fn batching_that_pays_only_at_the_margin_widens_the_range_into_a_tie() {
        // `tiny`'s flips: 1x1's batch of 8 costs 0.30 ms against one request
        // after another's break-even 0.07 x 4.5 = 0.315 ms (5 % under it), so
        // its capacity counts batch 8's CPU per item (0.04 ms: 2 / 0.16 ms =
        // 12.5k/s) or, 10 % dearer, only batch 1's (0.07: 2 / 0.19 = 10.5k/s).
        let serving = ms(0.12);
        // Batches of 2 and 4 never pay (0.15 and 0.30 ms).
        let table = |b: usize| match b {
            1 => 0.07,
            2 => 0.15,
            _ => 0.30,
        };
        let one = cand(1, 1, table, |b| if b == 8 { 0.04 } else { 0.07 });
        assert_eq!(one.batches_up_to(), 8);
        let (lo, hi) = one.capacity_range(2, ms(50.0), serving);
        assert!((lo - 10526.3).abs() < 1.0 && (hi - 12500.0).abs() < 1.0, "{lo} {hi}");
        // 1x2 batches clearly (batch 8 at 0.29 ms against 0.45): 2 / (0.05 + 0.12) ms = 11.8k/s.
        let two_threads = cand(1, 2, |b| [0.10, 0.16, 0.21, 0.29][b.trailing_zeros() as usize], |b| if b == 8 { 0.05 } else { 0.11 });
        assert_eq!(two_threads.capacity_range(2, ms(50.0), serving).0, two_threads.capacity_rps(2, ms(50.0), serving));
        // 1x1 measured without its batches (batch 8 dearer: 0.33 ms) is below 1x2 by 11 %, but
        // its range reaches it: a tie, which 1x1's faster single request wins.
        let unlucky = cand(1, 1, |b| if b == 8 { 0.33 } else { table(b) }, |b| if b == 8 { 0.04 } else { 0.07 });
        assert_eq!(unlucky.batches_up_to(), 1);
        let all = [two_threads, unlucky];
        assert!(all[1].capacity_rps(2, ms(50.0), serving) < 0.9 * all[0].capacity_rps(2, ms(50.0), serving));
        assert_eq!(choose(&all, 2, ms(50.0), serving), 1);
    }

    #[test]
    fn with_the_latency_path_a_tie_goes_to_the_workers_not_to_the_all_core_sets_single_request() {
        // `small`'s kind: 1x2 answers one request in 5 ms, 2x1 in 8.6 ms on
        // a worker; 2x1 has the capacity (2 / 8.6 ms = 233/s against 200/s),
        // and rounds 15 % apart make it a tie.
        let one_by_two = with_rounds(cand(1, 2, |b| 5.0 * b as f64, |_| 8.8), [1.0, 0.9, 1.05]);
        let two_by_one = with_rounds(cand(2, 1, |b| 8.6 * b as f64, |_| 8.2), [1.0, 1.15, 0.98]);
        let all = [one_by_two, two_by_one];
        // One set of sessions: the tie goes to the faster single request, 1x2.
        assert_eq!(choose(&all, 2, ms(50.0), SERVING), 0);
        assert_eq!(choose_with(&all, 2, ms(50.0), SERVING, false), 0);
        // With the latency path, 1x2 is kept beside 2x1 and answers a lone
        // request there too: the singles are equal, the workers side by side win.
        assert_eq!(latency_candidate(&all, 1, 2), Some(0));
        assert_eq!(choose_with(&all, 2, ms(50.0), SERVING, true), 1);
        // Tied at the medians too, 1x2 a little ahead (200/s against 2 /
        // 10.1 ms = 198/s): the tie still goes to the workers side by side.
        let near = [all[0].clone(), cand(2, 1, |b| 10.1 * b as f64, |_| 8.2)];
        assert!(near[0].capacity_rps(2, ms(50.0), SERVING) > near[1].capacity_rps(2, ms(50.0), SERVING));
        assert_eq!(choose_with(&near, 2, ms(50.0), SERVING, true), 1);
        assert_eq!(choose_with(&near, 2, ms(50.0), SERVING, false), 0);
    }

    #[test]
    fn when_nothing_meets_the_target_the_fastest_single_request_wins() {
        let slow = cand(2, 1, |b| 80.0 * b as f64, |_| 80.0);
        let less_slow = cand(1, 2, |b| 60.0 * b as f64, |_| 100.0);
        assert_eq!(choose(&[slow, less_slow], 2, ms(50.0), SERVING), 1);
    }
}
