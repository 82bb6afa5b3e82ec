//! The servo loop's side of the recording: a [`LiveRecorder`] (sampler and
//! writer threads, bounded queue) or nothing. Event times are converted from
//! the run clock (since the control loop's start) to the episode clock.

use std::time::{Duration, Instant};

use crate::record::live::{Event, LiveRecorder, LiveStats, Snapshot};
use crate::record::{RecordError, RecordingSummary};

pub(crate) use crate::record::live::Event as Record;

/// Sends records to the recording threads; does nothing without a recording.
pub(crate) struct RecordingHandle {
    live: Option<LiveRecorder>,
    /// Run time of the episode start (run clock - offset = episode clock).
    offset: Duration,
}

impl RecordingHandle {
    pub fn none() -> Self {
        Self { live: None, offset: Duration::ZERO }
    }

    /// Wraps a started recorder whose epoch is `offset` after `t0`, the run start.
    pub fn new(live: LiveRecorder, t0: Instant) -> Self {
        let offset = live.epoch().saturating_duration_since(t0);
        Self { live: Some(live), offset }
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
    pub fn finish(self, extra: std::collections::BTreeMap<String, String>) -> Result<Option<(RecordingSummary, LiveStats)>, RecordError> {
        self.live.map(|live| live.finish(extra)).transpose()
    }
}
