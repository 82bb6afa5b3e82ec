//! The recorder behind an owner thread, so file writes never delay a servo
//! tick. The servo thread sends records; the thread writes them in order.

use std::collections::BTreeMap;
use std::path::Path;
use std::thread::JoinHandle;
use std::time::Duration;

use crossbeam_channel::{Receiver, Sender};

use crate::record::{ChunkRecord, DeadlineMissRecord, InterventionRecord, RecordError, Recorder};

pub(crate) enum Record {
    Joints(Duration, [f64; 16]),
    Tactile(Duration, Vec<f32>),
    Camera { t: Duration, camera: String, width: u32, height: u32, rgb: Vec<u8> },
    Chunk(Duration, ChunkRecord),
    Target(Duration, u64, [f64; 13]),
    Intervention(Duration, InterventionRecord),
    DeadlineMiss(Duration, DeadlineMissRecord),
    Event(Duration, String, String),
    Flush,
}

/// Sends records to the writer thread; does nothing without a recording.
pub(crate) struct RecordingHandle {
    tx: Option<Sender<Record>>,
    thread: Option<JoinHandle<Result<BTreeMap<String, u64>, RecordError>>>,
}

impl RecordingHandle {
    pub fn none() -> Self {
        Self { tx: None, thread: None }
    }

    pub fn start(
        path: &Path,
        run_config: serde_json::Value,
        model_id: &str,
        model_hash: &str,
        joint_names: Vec<String>,
        actuator_names: Vec<String>,
    ) -> Result<Self, RecordError> {
        let recorder = Recorder::create(path, &run_config, model_id, model_hash)?;
        let (tx, rx) = crossbeam_channel::unbounded();
        let thread = std::thread::Builder::new()
            .name("tacsushi-record".into())
            .spawn(move || write_all(recorder, rx, joint_names, actuator_names))
            .map_err(RecordError::Io)?;
        Ok(Self { tx: Some(tx), thread: Some(thread) })
    }

    pub fn send(&self, record: Record) {
        if let Some(tx) = &self.tx {
            let _ = tx.send(record);
        }
    }

    pub fn enabled(&self) -> bool {
        self.tx.is_some()
    }

    /// Writes what is queued, finishes the file, returns message counts.
    pub fn finish(mut self) -> Result<BTreeMap<String, u64>, RecordError> {
        drop(self.tx.take());
        match self.thread.take() {
            Some(t) => t.join().unwrap_or_else(|_| Err(RecordError::Io(std::io::Error::other("recorder thread panicked")))),
            None => Ok(BTreeMap::new()),
        }
    }
}

fn write_all(
    mut recorder: Recorder,
    rx: Receiver<Record>,
    joint_names: Vec<String>,
    actuator_names: Vec<String>,
) -> Result<BTreeMap<String, u64>, RecordError> {
    let joints: Vec<&str> = joint_names.iter().map(String::as_str).collect();
    let actuators: Vec<&str> = actuator_names.iter().map(String::as_str).collect();
    let mut first_error = None;
    for record in rx {
        let result = match record {
            Record::Joints(t, q) => recorder.joints(t, &q, &joints),
            Record::Tactile(t, raw) => recorder.tactile(t, &raw),
            Record::Camera { t, camera, width, height, rgb } => recorder.camera(t, &camera, width, height, &rgb),
            Record::Chunk(t, c) => recorder.chunk(t, &c),
            Record::Target(t, step, targets) => recorder.target(t, step, &targets, &actuators),
            Record::Intervention(t, i) => recorder.intervention(t, &i),
            Record::DeadlineMiss(t, m) => recorder.deadline_miss(t, &m),
            Record::Event(t, kind, detail) => recorder.event(t, &kind, &detail),
            Record::Flush => recorder.flush(),
        };
        if let Err(e) = result {
            tracing::error!(error = %e, "recording failed; the rollout goes on without it");
            first_error.get_or_insert(e);
            break;
        }
    }
    let summary = recorder.finish()?;
    match first_error {
        Some(e) => Err(e),
        None => Ok(summary.messages),
    }
}
