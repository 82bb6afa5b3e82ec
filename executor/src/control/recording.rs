//! The servo loop's side of the recording: a [`LiveRecorder`] (sampler and
//! writer threads, bounded queue) or nothing. Event times are converted from
//! the run clock (since the control loop's start) to the episode clock.
//! Servo commands are batched here, on the servo thread, into blocks of a
//! few ticks (about one per frame) and handed over whole: one `try_send` per
//! block, never a wait.

use std::time::{Duration, Instant};

use crate::record::live::{Event, LiveRecorder, LiveStats, Snapshot};
use crate::record::{CommandBlock, RecordError, RecordingSummary};

pub(crate) use crate::record::live::Event as Record;

/// Most servo commands per `/hand/commands` block (a servo rate far above
/// the record rate still hands a block over several times a second).
pub(crate) const MAX_COMMANDS_PER_BLOCK: usize = 64;

/// Sends records to the recording threads; does nothing without a recording.
pub(crate) struct RecordingHandle {
    live: Option<LiveRecorder>,
    /// Run time of the episode start (run clock - offset = episode clock).
    offset: Duration,
    /// Commands not yet handed over, and how many make a block.
    block: CommandBlock,
    per_block: usize,
}

impl RecordingHandle {
    pub fn none() -> Self {
        Self { live: None, offset: Duration::ZERO, block: CommandBlock::default(), per_block: 1 }
    }

    /// Wraps a started recorder whose epoch is `offset` after `t0`, the run
    /// start; servo commands go to it in blocks of `per_block` (at least 1).
    pub fn new(live: LiveRecorder, t0: Instant, per_block: usize) -> Self {
        let offset = live.epoch().saturating_duration_since(t0);
        let per_block = per_block.clamp(1, MAX_COMMANDS_PER_BLOCK);
        Self { live: Some(live), offset, block: CommandBlock::with_capacity(0, per_block), per_block }
    }

    /// Notes a command the driver has taken on `tick` (`sent`: when it
    /// returned) for `/hand/commands`; hands the block over when it is full.
    /// Never blocks (see [`LiveRecorder::send_commands`]).
    pub fn command(&mut self, tick: u64, sent: Instant, targets: &[f64; 13]) {
        let Some(live) = &self.live else { return };
        let epoch = live.epoch();
        let ns = match sent.checked_duration_since(epoch) {
            Some(d) => i64::try_from(d.as_nanos()).unwrap_or(i64::MAX),
            None => -i64::try_from(epoch.duration_since(sent).as_nanos()).unwrap_or(i64::MAX),
        };
        self.block.push(tick, ns, targets);
        if self.block.len() >= self.per_block {
            self.hand_over_commands();
        }
    }

    /// Hands the commands noted so far to the writer (a partial block).
    fn hand_over_commands(&mut self) {
        let Some(live) = &self.live else { return };
        if self.block.is_empty() {
            return;
        }
        let next = self.block.first_index + self.block.len() as u64;
        let block = std::mem::replace(&mut self.block, CommandBlock::with_capacity(next, self.per_block));
        live.send_commands(block);
    }

    /// Queues `record` (`t` on the run clock); never blocks.
    pub fn send(&self, record: Record) {
        let Some(live) = &self.live else { return };
        let shift = |t: Duration| t.saturating_sub(self.offset);
        live.send(match record {
            Event::Chunk(t, c) => Event::Chunk(shift(t), c),
            Event::Intervention(t, i) => Event::Intervention(shift(t), i),
            Event::DeadlineMiss(t, m) => Event::DeadlineMiss(shift(t), m),
            Event::Event(t, k, d) => Event::Event(shift(t), k, d),
            Event::Flush => Event::Flush,
        });
    }

    /// Stores the servo state for the frame sampler; never blocks.
    pub fn publish(&self, snapshot: &Snapshot) {
        if let Some(live) = &self.live {
            live.tap().publish(snapshot);
        }
    }

    pub fn enabled(&self) -> bool {
        self.live.is_some()
    }

    /// Writes what is queued, finishes the file; `extra` joins the counts in
    /// its `recording_stats` record.
    pub fn finish(
        mut self,
        extra: std::collections::BTreeMap<String, String>,
    ) -> Result<Option<(RecordingSummary, LiveStats)>, RecordError> {
        self.hand_over_commands();
        self.live.map(|live| live.finish(extra)).transpose()
    }
}
