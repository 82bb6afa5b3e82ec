//! Which of two warm session sets computes the next batch: the latency path
//! (one set whose sessions use every core as intra-op threads: the fastest
//! single request) or the throughput path (the measured schedule's workers,
//! typically one single-threaded set per core: the most requests per second).
//!
//! The two never compute at once, so the cores are never oversubscribed: a
//! worker that wants the latency path waits for every throughput batch to end,
//! and throughput batches wait for a latency batch to end ([`Gate`]). The
//! choice is made per batch by [`choose_path`], from the warm-up's measured
//! costs of both sets, the number of requests waiting and their deadlines,
//! and only while the throughput workers are idle: once one of them computes,
//! the server is under load and the others join it.
//!
//! Kept free of ONNX Runtime so that the rule is tested on synthetic tables
//! and a fake clock.

use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

/// Where a batch runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ComputePath {
    /// The set with every core as intra-op threads, one batch at a time.
    Latency,
    /// The schedule's workers, side by side.
    Throughput,
}

impl ComputePath {
    /// Its name in logs and metrics.
    pub fn as_str(self) -> &'static str {
        match self {
            ComputePath::Latency => "latency",
            ComputePath::Throughput => "throughput",
        }
    }
}

/// What [`choose_path`] decides on: each path's measured cost of one request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PathCosts {
    /// One request on the latency set (all cores).
    pub latency: Duration,
    /// One request on one throughput worker while the others compute too.
    pub throughput: Duration,
    /// Throughput workers.
    pub workers: usize,
}

/// The outcome of running the waiting jobs on one path: deadlines missed,
/// then the time until the last one is done, then their completion times in sum.
#[derive(Debug, Clone, Copy, PartialEq, PartialOrd)]
struct Plan {
    misses: usize,
    makespan: Duration,
    completion: Duration,
}

/// The path for the next batch when the throughput workers are idle and
/// `deadlines` are those of the jobs waiting (the batch about to run first,
/// then the others, `None` for no deadline or not yet known), at `now`.
///
/// Each path is scored on running all of them: the latency path one after
/// another at `costs.latency` each; the throughput path `workers` at a time
/// at `costs.throughput` each, its makespan at least the rate at which the
/// workers drain a queue (`n x throughput / workers`: more requests arrive
/// while they run, to fill a worker left idle). The path that misses fewer
/// deadlines wins, then the one that is done sooner, then the one whose jobs
/// finish sooner in sum; a tie is the latency path's (the idle default).
///
/// So an idle server (one job) takes the latency path whenever it is the
/// faster single request, a queue at least as deep as `throughput /
/// latency` takes the workers, and a deadline that only the latency path
/// meets takes it whatever the queue.
pub fn choose_path(costs: &PathCosts, deadlines: &[Option<Instant>], now: Instant) -> ComputePath {
    if deadlines.is_empty() || costs.latency.is_zero() || costs.throughput.is_zero() {
        return ComputePath::Throughput;
    }
    let latency = plan(deadlines, now, |i| costs.latency * (i as u32 + 1), costs.latency * deadlines.len() as u32);
    let workers = costs.workers.max(1);
    let rate = costs.throughput.mul_f64(deadlines.len() as f64 / workers as f64).max(costs.throughput);
    let throughput = plan(deadlines, now, |i| costs.throughput * (i / workers + 1) as u32, rate);
    if throughput < latency { ComputePath::Throughput } else { ComputePath::Latency }
}

fn plan(deadlines: &[Option<Instant>], now: Instant, done_at: impl Fn(usize) -> Duration, makespan: Duration) -> Plan {
    let mut p = Plan { misses: 0, makespan, completion: Duration::ZERO };
    for (i, d) in deadlines.iter().enumerate() {
        let t = done_at(i);
        p.completion += t;
        if d.is_some_and(|d| now + t > d) {
            p.misses += 1;
        }
    }
    p
}

/// Who computes now: a latency batch, or some throughput batches (never both).
#[derive(Debug, Default)]
struct GateState {
    latency: bool,
    throughput: usize,
    /// The waiter a latency batch is owed to: it found a deadline that only
    /// the latency path meets while throughput batches computed. Until it has
    /// entered, no new batch starts but its own, so no one else can take the
    /// hand-off (a worker ending a throughput batch and coming straight back
    /// would otherwise be first in while the waiter still sleeps).
    wanted: Option<u64>,
    /// The next waiter's number.
    next_waiter: u64,
    /// The deadlines of the batches held by workers waiting at the gate, by
    /// waiter: they are waiting jobs too, and the rule counts them.
    held: Vec<(u64, Vec<Option<Instant>>)>,
}

impl GateState {
    /// Whether waiter `me` must wait: a latency batch computes, the
    /// hand-off is owed to another waiter, or it is owed to `me` and
    /// throughput batches still compute.
    fn must_wait(&self, me: u64) -> bool {
        self.latency || self.wanted.is_some_and(|w| w != me || self.throughput > 0)
    }
}

/// Keeps the two paths from computing at once, and decides each batch's path
/// ([`Gate::enter`]). Shared by the throughput workers; whichever of them
/// formed the batch runs it, on its own sessions or on the latency set.
#[derive(Debug)]
pub struct Gate {
    state: Mutex<GateState>,
    changed: Condvar,
    costs: PathCosts,
}

/// A batch's right to compute on its path; dropping it lets the other path in.
#[derive(Debug)]
pub struct Entry<'a> {
    gate: &'a Gate,
    path: ComputePath,
}

impl Entry<'_> {
    /// The path the batch runs on.
    pub fn path(&self) -> ComputePath {
        self.path
    }
}

impl Drop for Entry<'_> {
    fn drop(&mut self) {
        let mut s = self.gate.lock();
        match self.path {
            ComputePath::Latency => s.latency = false,
            ComputePath::Throughput => s.throughput = s.throughput.saturating_sub(1),
        }
        drop(s);
        self.gate.changed.notify_all();
    }
}

impl Gate {
    /// A gate deciding on `costs`.
    pub fn new(costs: PathCosts) -> Self {
        Self { state: Mutex::new(GateState::default()), changed: Condvar::new(), costs }
    }

    /// The costs it decides on.
    pub fn costs(&self) -> PathCosts {
        self.costs
    }

    fn lock(&self) -> MutexGuard<'_, GateState> {
        // A panic while holding it cannot leave the counts half-updated.
        self.state.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
    }

    /// Waits until the batch may compute and says on which path. `batch` are
    /// the deadlines of the batch's jobs; `others` (read after any wait, so
    /// they are current) those of the other jobs waiting for this worker
    /// (queued, being prepared); the batches other workers hold while they
    /// wait here count too ([`choose_path`] decides on all of them, this
    /// batch first). While throughput batches compute the answer is the
    /// throughput path, unless only the latency path meets this batch's
    /// first deadline: then the latency batch is owed to this caller, no
    /// other batch starts, and it runs when the running ones end (the rule
    /// decides again then, on the deadlines of that moment).
    pub fn enter(&self, batch: &[Option<Instant>], mut others: impl FnMut() -> Vec<Option<Instant>>) -> Entry<'_> {
        let mut s = self.lock();
        let me = s.next_waiter;
        s.next_waiter = s.next_waiter.wrapping_add(1);
        s.held.push((me, batch.to_vec()));
        loop {
            while s.must_wait(me) {
                s = self.changed.wait(s).unwrap_or_else(|poisoned| poisoned.into_inner());
            }
            let mut d = batch.to_vec();
            d.extend(others());
            for (_, held) in s.held.iter().filter(|(w, _)| *w != me) {
                d.extend_from_slice(held);
            }
            let now = Instant::now();
            let path = if s.throughput == 0 {
                choose_path(&self.costs, &d, now)
            } else if only_latency_meets(&self.costs, &d, now) {
                s.wanted = Some(me);
                continue;
            } else {
                ComputePath::Throughput
            };
            let owed = s.wanted == Some(me);
            if owed {
                s.wanted = None;
            }
            s.held.retain(|(w, _)| *w != me);
            match path {
                ComputePath::Latency => s.latency = true,
                ComputePath::Throughput => s.throughput += 1,
            }
            drop(s);
            if owed {
                // The others held back by the hand-off may look again.
                self.changed.notify_all();
            }
            return Entry { gate: self, path };
        }
    }
}

/// Whether the first job's deadline is met at the latency path's cost and
/// missed at the throughput path's.
fn only_latency_meets(costs: &PathCosts, deadlines: &[Option<Instant>], now: Instant) -> bool {
    deadlines.first().copied().flatten().is_some_and(|d| now + costs.latency <= d && now + costs.throughput > d)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(v: f64) -> Duration {
        Duration::from_secs_f64(v / 1e3)
    }

    /// `small` on the 2-core box as issue #26 quotes warm-up: 1x2 runs one
    /// request in 3.39 ms, 2x1 in 5.74 ms on each worker.
    const SMALL: PathCosts = PathCosts { latency: Duration::from_micros(3390), throughput: Duration::from_micros(5740), workers: 2 };

    #[test]
    fn an_idle_queue_takes_the_latency_path() {
        let now = Instant::now();
        assert_eq!(choose_path(&SMALL, &[None], now), ComputePath::Latency);
        // Nothing waiting at all is no batch: nothing to run on the latency set.
        assert_eq!(choose_path(&SMALL, &[], now), ComputePath::Throughput);
    }

    #[test]
    fn a_deep_queue_takes_the_workers() {
        let now = Instant::now();
        // Two waiting: one after another 6.78 ms, side by side 5.74 ms.
        for n in 2..=16 {
            assert_eq!(choose_path(&SMALL, &vec![None; n], now), ComputePath::Throughput, "{n} waiting");
        }
        // A latency set barely faster than a worker: one waiting still takes it.
        let close = PathCosts { latency: ms(5.5), ..SMALL };
        assert_eq!(choose_path(&close, &[None], now), ComputePath::Latency);
        assert_eq!(choose_path(&close, &[None, None], now), ComputePath::Throughput);
        // A latency set three times faster than a worker of two: the queue must
        // be deeper than 2 before the workers drain it sooner... never, with
        // two workers: 3 x n ms one after another against n x 9 / 2 side by side.
        let fast = PathCosts { latency: ms(3.0), throughput: ms(9.0), workers: 2 };
        assert_eq!(choose_path(&fast, &[None; 8], now), ComputePath::Latency);
    }

    #[test]
    fn a_slower_latency_set_is_never_taken() {
        // `tiny`: one thread computes it as fast as two (serving-bound).
        let tiny = PathCosts { latency: ms(0.09), throughput: ms(0.062), workers: 1 };
        let now = Instant::now();
        assert_eq!(choose_path(&tiny, &[None], now), ComputePath::Throughput);
        assert_eq!(choose_path(&tiny, &[None; 4], now), ComputePath::Throughput);
    }

    #[test]
    fn a_deadline_only_the_latency_path_can_meet_takes_it() {
        let now = Instant::now();
        // Four waiting, the first due in 4 ms: a worker needs 5.74, the latency set 3.39.
        let mut d = vec![None; 4];
        d[0] = Some(now + ms(4.0));
        assert_eq!(choose_path(&SMALL, &d, now), ComputePath::Latency);
        // Due in 6 ms: both meet it, and the deep queue takes the workers.
        d[0] = Some(now + ms(6.0));
        assert_eq!(choose_path(&SMALL, &d, now), ComputePath::Throughput);
        // Due in 3 ms: neither meets it; the queue decides.
        d[0] = Some(now + ms(3.0));
        assert_eq!(choose_path(&SMALL, &d, now), ComputePath::Throughput);
        assert!(only_latency_meets(&SMALL, &[Some(now + ms(4.0))], now));
        assert!(!only_latency_meets(&SMALL, &[Some(now + ms(6.0))], now));
        assert!(!only_latency_meets(&SMALL, &[None], now));
    }

    #[test]
    fn ties_go_to_the_sooner_completions_then_to_the_latency_path() {
        let now = Instant::now();
        // Two waiting, 5 ms alone against 10 ms on each of two workers: both
        // done in 10 ms, no deadlines; one after another finishes them at 5
        // and 10 ms (15 in sum), side by side at 10 and 10 (20): the sum decides.
        let even = PathCosts { latency: ms(5.0), throughput: ms(10.0), workers: 2 };
        let d = [None, None];
        let latency = plan(&d, now, |i| even.latency * (i as u32 + 1), even.latency * 2);
        let throughput = plan(&d, now, |i| even.throughput * (i as u32 / 2 + 1), even.throughput);
        assert_eq!((latency.misses, latency.makespan), (throughput.misses, throughput.makespan), "a tie up to the sum");
        assert!(latency.completion < throughput.completion, "{latency:?} {throughput:?}");
        assert_eq!(choose_path(&even, &d, now), ComputePath::Latency);
        // The same with both deadlines missed on either path: still the sum.
        let missed = [Some(now + ms(1.0)), Some(now + ms(1.0))];
        assert_eq!(choose_path(&even, &missed, now), ComputePath::Latency);
        // A full tie (one waiting, the same cost on both): the latency path.
        let same = PathCosts { latency: ms(5.0), throughput: ms(5.0), workers: 2 };
        assert_eq!(choose_path(&same, &[None], now), ComputePath::Latency);
        assert_eq!(choose_path(&PathCosts { workers: 1, ..same }, &[None, None, None], now), ComputePath::Latency);
        // Fewer misses beats a sooner makespan: a deadline at 5 ms that only
        // the latency set meets, with a queue the workers drain sooner.
        let mut d = vec![None; 6];
        d[0] = Some(now + ms(5.0));
        assert_eq!(choose_path(&PathCosts { latency: ms(5.0), throughput: ms(6.0), workers: 2 }, &d, now), ComputePath::Latency);
    }

    /// Waits (timing-free) until `gate`'s state satisfies `f`.
    fn until(gate: &Gate, f: impl Fn(&GateState) -> bool) {
        while !f(&gate.lock()) {
            std::thread::yield_now();
        }
    }

    /// `SMALL` in seconds: a deadline 125 s away is met by the latency set
    /// (100 s) and missed by a worker (150 s), and never passes while a test
    /// runs, however slow the host; a queue of two or more takes the workers.
    const SLOW: PathCosts = PathCosts { latency: Duration::from_secs(100), throughput: Duration::from_secs(150), workers: 2 };

    fn due() -> Option<Instant> {
        Some(Instant::now() + Duration::from_secs(125))
    }

    #[test]
    fn the_gate_never_lets_both_paths_compute_at_once() {
        let gate = Gate::new(SLOW);
        // Idle, one waiting: the latency path.
        let first = gate.enter(&[None], Vec::new);
        assert_eq!(first.path(), ComputePath::Latency);
        drop(first);
        // Deep: the workers, and a second batch joins them whatever its queue.
        let a = gate.enter(&[None], || vec![None; 3]);
        assert_eq!(a.path(), ComputePath::Throughput);
        let b = gate.enter(&[None], Vec::new);
        assert_eq!(b.path(), ComputePath::Throughput, "a worker computes: the others join it");
        // A batch whose deadline only the latency path meets waits for both to end.
        std::thread::scope(|scope| {
            let (tx, rx) = std::sync::mpsc::channel();
            let gate = &gate;
            scope.spawn(move || {
                let e = gate.enter(&[due()], Vec::new);
                tx.send(e.path()).unwrap();
            });
            until(gate, |s| s.wanted.is_some());
            drop(a);
            assert!(rx.recv_timeout(Duration::from_millis(50)).is_err(), "one throughput batch still computes");
            drop(b);
            assert_eq!(rx.recv().unwrap(), ComputePath::Latency);
        });
        let s = gate.lock();
        assert!(!s.latency && s.throughput == 0 && s.wanted.is_none() && s.held.is_empty(), "{s:?}");
    }

    #[test]
    fn the_latency_hand_off_cannot_be_taken_by_a_worker_coming_back() {
        let gate = Gate::new(SLOW);
        let running = gate.enter(&[None], || vec![None; 3]);
        assert_eq!(running.path(), ComputePath::Throughput);
        std::thread::scope(|scope| {
            // Made in here, so that a failed assertion drops the senders and
            // the threads end instead of waiting for ever.
            let (tx, rx) = std::sync::mpsc::channel();
            let (release_tx, release_rx) = std::sync::mpsc::channel::<()>();
            let (back_tx, back_rx) = std::sync::mpsc::channel();
            let gate = &gate;
            // A batch whose deadline only the latency set meets.
            scope.spawn(move || {
                let e = gate.enter(&[due()], Vec::new);
                let alone = { gate.lock().throughput == 0 };
                tx.send((e.path(), alone)).unwrap();
                let _ = release_rx.recv();
            });
            until(gate, |s| s.wanted.is_some());
            // The throughput batch ends and its worker comes straight back
            // with a deep queue, maybe before the waiting side has woken: it
            // must not start a throughput batch in between.
            drop(running);
            scope.spawn(move || {
                let e = gate.enter(&[None], || vec![None; 7]);
                let _ = back_tx.send(e.path());
            });
            let (path, alone) = rx.recv().expect("the owed latency batch");
            assert_eq!(path, ComputePath::Latency);
            assert!(alone, "a throughput batch computed beside the latency batch");
            assert!(back_rx.try_recv().is_err(), "entered while the latency batch computes");
            release_tx.send(()).unwrap();
            assert_eq!(back_rx.recv().unwrap(), ComputePath::Throughput, "a deep queue, after the latency batch");
        });
    }

    #[test]
    fn batches_held_at_the_gate_count_as_waiting() {
        let gate = Gate::new(SMALL);
        // One request alone takes the latency set.
        let latency = gate.enter(&[None], Vec::new);
        assert_eq!(latency.path(), ComputePath::Latency);
        std::thread::scope(|scope| {
            let (tx, rx) = std::sync::mpsc::channel();
            let mut releases = Vec::new();
            let gate = &gate;
            // Two workers each hold one request while it computes. Each alone
            // would take the latency set after it (one after another: 2 x 3.39
            // ms); together they are two waiting, which the workers run side
            // by side (5.74 ms).
            for _ in 0..2 {
                let tx = tx.clone();
                let (release_tx, release_rx) = std::sync::mpsc::channel::<()>();
                releases.push(release_tx);
                scope.spawn(move || {
                    let e = gate.enter(&[None], Vec::new);
                    tx.send(e.path()).unwrap();
                    // Computing until the test has both answers.
                    let _ = release_rx.recv();
                });
            }
            until(gate, |s| s.held.len() == 2);
            drop(latency);
            assert_eq!(rx.recv().unwrap(), ComputePath::Throughput);
            // Were the first on the latency set, the second would wait for it.
            assert_eq!(rx.recv_timeout(Duration::from_secs(60)), Ok(ComputePath::Throughput), "the second joins the first");
            drop(releases);
        });
    }
}
