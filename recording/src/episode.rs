//! Episodes: what a recording is about (task, instruction, policy, outcome),
//! numbered files in an episode directory, and labelling the outcome after
//! the trial.
//!
//! # Labelling rewrites the file atomically
//!
//! The outcome lives in the file's own [`EPISODE_METADATA`] record, so an
//! episode is one self-contained file for dataset tools (a sidecar would be
//! lost when files are copied one by one). MCAP cannot edit a record in
//! place (records are length-prefixed inside a CRC-checked data section, and
//! the summary indexes their offsets), so [`label`] streams every record into
//! `FILE.labelling.tmp` in the same directory with the new metadata,
//! `fsync`s it and `rename`s it over `FILE` (then syncs the directory). A
//! crash at any point leaves either the old file or the new one, never a
//! half-written episode; an unfinished temporary is removed on the next try.
//! The cost is one pass over the file (an episode of a few minutes is tens
//! of MB: well under a second).

use std::collections::{BTreeMap, HashMap};
use std::fs::{File, OpenOptions};
use std::io::{self, BufWriter};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use mcap::records::{MessageHeader, Metadata, Record};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::{WriteOptions, Writer};

use super::{EPISODE_METADATA, RecordError, read_retrying};
use tacsushi_hand::{Actuator, Joint};

/// `format` key of the episode metadata: the version of the layout in
/// `recording/RECORDING.md`.
pub const EPISODE_FORMAT: &str = "tacsushi-episode/1";

/// Who produced the actions of an episode.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Policy {
    /// A served model.
    Model {
        /// The spec's `model_id`.
        id: String,
        /// The spec's `model_hash`.
        hash: String,
    },
    /// A human operator.
    Teleop,
    /// A scripted demonstrator (`tacsushi-executor collect`).
    Scripted,
}

impl Policy {
    /// `policy` metadata value: the model hash, `teleop` or `scripted`.
    pub fn as_metadata(&self) -> String {
        match self {
            Policy::Model { hash, .. } => hash.clone(),
            Policy::Teleop => "teleop".to_owned(),
            Policy::Scripted => "scripted".to_owned(),
        }
    }

    /// The model id, `teleop` or `scripted`.
    pub fn model_id(&self) -> &str {
        match self {
            Policy::Model { id, .. } => id,
            Policy::Teleop => "teleop",
            Policy::Scripted => "scripted",
        }
    }
}

/// How a trial ended, as the operator judged it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// The task was done.
    Success,
    /// It was not.
    Failure,
    /// Not judged yet (every episode starts so).
    Unlabelled,
}

impl Outcome {
    /// The metadata value.
    pub fn as_str(self) -> &'static str {
        match self {
            Outcome::Success => "success",
            Outcome::Failure => "failure",
            Outcome::Unlabelled => "unlabelled",
        }
    }

    /// Every outcome, in the order the CLI lists them.
    pub const ALL: [Outcome; 3] = [Outcome::Success, Outcome::Failure, Outcome::Unlabelled];

    /// Parses a metadata value.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "success" => Some(Outcome::Success),
            "failure" => Some(Outcome::Failure),
            "unlabelled" => Some(Outcome::Unlabelled),
            _ => None,
        }
    }
}

/// The description of one episode (the [`EPISODE_METADATA`] record).
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// Task name, e.g. `rice_ball`.
    pub task: String,
    /// Instruction given to the policy.
    pub instruction: String,
    /// Who acted.
    pub policy: Policy,
    /// Synchronized frames per second.
    pub record_hz: f64,
    /// Cameras recorded: name, width, height.
    pub cameras: Vec<(String, u32, u32)>,
}

impl Episode {
    /// The metadata record's key/values (outcome `unlabelled`).
    pub fn metadata(&self, start_unix_ns: u64) -> BTreeMap<String, String> {
        let cameras: Vec<serde_json::Value> =
            self.cameras.iter().map(|(n, w, h)| serde_json::json!({"name": n, "width": w, "height": h})).collect();
        let joined = |names: Vec<&str>| names.join(",");
        [
            ("format", EPISODE_FORMAT.to_owned()),
            ("task", self.task.clone()),
            ("instruction", self.instruction.clone()),
            ("policy", self.policy.as_metadata()),
            ("model_id", self.policy.model_id().to_owned()),
            ("outcome", Outcome::Unlabelled.as_str().to_owned()),
            ("record_hz", self.record_hz.to_string()),
            ("cameras", serde_json::Value::Array(cameras).to_string()),
            ("joint_names", joined(Joint::ALL.iter().map(|j| j.name()).collect())),
            ("actuator_names", joined(Actuator::ALL.iter().map(|a| a.name()).collect())),
            ("tactile_layout", "FF,MF,RF,TH x 17 taxels x 3 axes (x,y,z), tared counts".to_owned()),
            ("start_unix_ns", start_unix_ns.to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_owned(), v))
        .collect()
    }
}

/// Creates the next free `episode_NNNNNN.mcap` in `dir` (the directory is
/// created if missing; numbering continues after the highest number there)
/// and returns its path. The file is created with `create_new`, so two
/// executors writing into one directory never share a number.
pub fn episode_path(dir: &Path) -> Result<PathBuf, RecordError> {
    let open = |source| RecordError::Open { path: dir.to_owned(), source };
    std::fs::create_dir_all(dir).map_err(open)?;
    let mut next = 1u64;
    for entry in std::fs::read_dir(dir).map_err(open)? {
        let name = entry.map_err(open)?.file_name();
        let number = name.to_str().and_then(|n| n.strip_prefix("episode_")?.strip_suffix(".mcap")?.parse::<u64>().ok());
        if let Some(n) = number {
            next = next.max(n + 1);
        }
    }
    loop {
        let path = dir.join(format!("episode_{next:06}.mcap"));
        match OpenOptions::new().write(true).create_new(true).open(&path) {
            Ok(_) => return Ok(path),
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => next += 1,
            Err(source) => return Err(RecordError::Open { path, source }),
        }
    }
}

/// Sets the outcome of the episode in `path` (and `outcome_note`,
/// `labelled_unix_ns`), rewriting the file atomically (see the module docs).
/// Refuses a file that is not complete (left by a killed run: `mcap recover`
/// it first) or has no [`EPISODE_METADATA`] record.
pub fn label(path: &Path, outcome: Outcome, note: &str) -> Result<(), RecordError> {
    label_with(path, outcome, note, &[])
}

/// [`label`], and writes the metadata records `extra` (name, key/values)
/// into the file too, each replacing a record of the same name if there is
/// one: how an automatic judge stores its inputs and verdict beside the
/// outcome (the `judge` and `task` records of `recording/RECORDING.md`).
/// [`EPISODE_METADATA`] cannot be one of them.
pub fn label_with(path: &Path, outcome: Outcome, note: &str, extra: &[(String, BTreeMap<String, String>)]) -> Result<(), RecordError> {
    if extra.iter().any(|(name, _)| name == EPISODE_METADATA) {
        return Err(RecordError::Invalid(format!("the '{EPISODE_METADATA}' record is set by the outcome, not as an extra record")));
    }
    let tmp = {
        let mut name = path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
        name.push(".labelling.tmp");
        path.with_file_name(name)
    };
    let result = rewrite(path, &tmp, outcome, note, extra);
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

fn rewrite(path: &Path, tmp: &Path, outcome: Outcome, note: &str, extra: &[(String, BTreeMap<String, String>)]) -> Result<(), RecordError> {
    let mut input = File::open(path).map_err(|source| RecordError::Open { path: path.to_owned(), source })?;
    let limit = crate::record_length_limit(input.metadata()?.len());
    let out = File::create(tmp).map_err(|source| RecordError::Open { path: tmp.to_owned(), source })?;
    let mut writer: Option<Writer<BufWriter<File>>> = None;
    let mut out = Some(out);
    let mut reader =
        LinearReader::new_with_options(LinearReaderOptions::default().with_validate_chunk_crcs(true).with_record_length_limit(limit));
    let mut schemas: HashMap<u16, u16> = HashMap::new();
    let mut channels: HashMap<u16, u16> = HashMap::new();
    let mut found = false;
    let mut past_data_end = false;
    let labelled_ns = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
    loop {
        let record = match reader.next_event() {
            None => break,
            Some(Err(e)) => {
                return Err(RecordError::Invalid(format!(
                    "{} cannot be labelled: it is not a complete recording ({e}); run `mcap recover` on it first",
                    path.display()
                )));
            }
            Some(Ok(LinearReadEvent::ReadRequest(need))) => {
                let read = read_retrying(&mut input, reader.insert(need))?;
                reader.notify_read(read);
                continue;
            }
            Some(Ok(LinearReadEvent::Record { data, opcode })) => mcap::parse_record(opcode, data)?,
        };
        if let Record::Header(h) = &record {
            let Some(file) = out.take() else { continue };
            let options = WriteOptions::new()
                .compression(Some(mcap::Compression::Zstd))
                .compression_threads(0)
                .profile(h.profile.clone())
                .library(h.library.clone());
            writer = Some(options.create(BufWriter::new(file))?);
            continue;
        }
        let Some(w) = writer.as_mut() else { continue };
        match record {
            Record::Schema { header, data } if !past_data_end => {
                let id = w.add_schema(&header.name, &header.encoding, &data)?;
                schemas.insert(header.id, id);
            }
            Record::Channel(c) if !past_data_end => {
                let schema = schemas.get(&c.schema_id).copied().unwrap_or(0);
                let id = w.add_channel(schema, &c.topic, &c.message_encoding, &c.metadata)?;
                channels.insert(c.id, id);
            }
            Record::Message { header, data } if !past_data_end => {
                let Some(&channel_id) = channels.get(&header.channel_id) else {
                    return Err(RecordError::Invalid(format!("message on unknown channel {}", header.channel_id)));
                };
                w.write_to_known_channel(&MessageHeader { channel_id, ..header }, &data)?;
            }
            Record::Metadata(mut m) if m.name == EPISODE_METADATA && !past_data_end => {
                found = true;
                m.metadata.insert("outcome".to_owned(), outcome.as_str().to_owned());
                m.metadata.insert("outcome_note".to_owned(), note.to_owned());
                m.metadata.insert("labelled_unix_ns".to_owned(), labelled_ns.to_string());
                w.write_metadata(&m)?;
                for (name, metadata) in extra {
                    w.write_metadata(&Metadata { name: name.clone(), metadata: metadata.clone() })?;
                }
            }
            // Replaced by the extra record of the same name.
            Record::Metadata(m) if !past_data_end && extra.iter().any(|(name, _)| *name == m.name) => {}
            Record::Metadata(m) if !past_data_end => w.write_metadata(&Metadata { name: m.name, metadata: m.metadata })?,
            Record::DataEnd(_) => past_data_end = true,
            _ => {}
        }
    }
    let Some(mut w) = writer else {
        return Err(RecordError::NotMcap { path: path.to_owned(), reason: "no MCAP header".to_owned() });
    };
    if !found {
        return Err(RecordError::Invalid(format!(
            "{} has no '{EPISODE_METADATA}' metadata record (not an episode written by this executor)",
            path.display()
        )));
    }
    w.finish()?;
    let file = w.into_inner().into_inner().map_err(io::IntoInnerError::into_error)?;
    file.sync_all()?;
    drop(file);
    std::fs::rename(tmp, path)?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        // The rename itself survives a power cut only once the directory is synced.
        File::open(dir)?.sync_all()?;
    }
    Ok(())
}
