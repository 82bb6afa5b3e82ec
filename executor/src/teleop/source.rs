//! Where landmark lines come from: a UDP socket, stdin, or a recorded file
//! replayed at its own pace. Each source runs on its own thread and hands
//! `(line, arrival)` pairs to the teleop loop through a bounded channel, so a
//! stalled tracker or a flood of datagrams never blocks the servo loop (a
//! full channel drops the newest line and counts it as overflow).
//!
//! All three read bytes and split them into lines the same way
//! ([`split_lines`]): each line is decoded on its own, so a byte that is not
//! UTF-8 spoils its line only (handed on as such; the gate counts it
//! malformed), never the stream. The checks are the [`super::landmarks::FrameGate`]'s,
//! whatever the source; a file's replay waits for each frame by the gate's own
//! [`Timeline`] rule, so a line dated far ahead is sent at once rather than
//! waited for.

use std::io::BufRead;
use std::net::{SocketAddr, UdpSocket};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, TrySendError, bounded};
use thiserror::Error;

pub use super::landmarks::Received;
use super::landmarks::{GateConfig, LandmarkFrame, Timeline};

/// Lines waiting for the teleop loop; more means the loop is far behind and
/// the oldest information is useless anyway.
const QUEUE: usize = 64;

/// A landmark source, as given on the command line.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum SourceSpec {
    /// JSON lines in UDP datagrams on this address (one or more lines each).
    Udp(SocketAddr),
    /// JSON lines on stdin.
    Stdin,
    /// A recorded JSON-lines file, replayed with its frames' own timing.
    File(PathBuf),
}

/// Why a source could not start.
#[derive(Debug, Error)]
pub enum SourceError {
    /// The UDP address could not be bound.
    #[error("--landmarks udp://{addr}: cannot bind: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// The cause.
        source: std::io::Error,
    },
    /// The file could not be read.
    #[error("--landmarks {path}: {source}")]
    File {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The flag's value is not a source.
    #[error("--landmarks {0:?}: expected udp://HOST:PORT, - (stdin) or a file")]
    Spec(String),
}

impl SourceSpec {
    /// Parses `udp://127.0.0.1:5005`, `-` or a path.
    pub fn parse(text: &str) -> Result<Self, SourceError> {
        if text == "-" {
            return Ok(Self::Stdin);
        }
        if let Some(addr) = text.strip_prefix("udp://") {
            return addr.parse().map(Self::Udp).map_err(|_| SourceError::Spec(text.to_owned()));
        }
        if text.is_empty() {
            return Err(SourceError::Spec(text.to_owned()));
        }
        Ok(Self::File(PathBuf::from(text)))
    }
}

/// The lines of `bytes`, split on `\n` (a `\r` before it is trailing
/// whitespace, removed by [`Received::decode`]), not yet decoded.
pub fn split_lines(bytes: &[u8]) -> impl Iterator<Item = &[u8]> {
    bytes.split(|b| *b == b'\n')
}

/// A running source.
pub struct LandmarkSource {
    /// Received lines.
    pub lines: Receiver<Received>,
    /// Lines dropped because the channel was full.
    pub overflow: Arc<AtomicU64>,
    /// Set when the source has no more lines (end of file or stdin).
    pub finished: Arc<AtomicBool>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Drop for LandmarkSource {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // A UDP or file thread notices within its poll period; stdin may
        // block in read, so it is left to end with the process.
        if let Some(t) = self.thread.take()
            && t.is_finished()
        {
            let _ = t.join();
        }
    }
}

/// Hands on one line's bytes, arrived now (blank lines are skipped).
fn offer(tx: &Sender<Received>, overflow: &AtomicU64, bytes: &[u8]) {
    if let Some(item) = Received::decode(bytes, Instant::now()) {
        send(tx, overflow, item);
    }
}

fn send(tx: &Sender<Received>, overflow: &AtomicU64, item: Received) {
    if let Err(TrySendError::Full(_)) = tx.try_send(item) {
        overflow.fetch_add(1, Ordering::Relaxed);
    }
}

/// Reads `input` to its end (or to a read error, or until `stop`), line by
/// line as bytes: stdin's loop, here for any reader.
fn read_lines(mut input: impl BufRead, tx: &Sender<Received>, overflow: &AtomicU64, stop: &AtomicBool) {
    let mut buf = Vec::new();
    loop {
        buf.clear();
        match input.read_until(b'\n', &mut buf) {
            Ok(0) => return,
            Ok(_) if stop.load(Ordering::Relaxed) => return,
            Ok(_) => {
                let line = buf.strip_suffix(b"\n").unwrap_or(&buf);
                offer(tx, overflow, line);
            }
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            // Stdin closed or unreadable: the source has ended.
            Err(_) => return,
        }
    }
}

impl LandmarkSource {
    /// Starts the source's thread, a file replayed with the default time-jump limit.
    pub fn start(spec: &SourceSpec) -> Result<Self, SourceError> {
        Self::start_with(spec, &GateConfig::default())
    }

    /// Starts the source's thread; a file is replayed by `gate`'s time-jump
    /// limit (the gate that will judge its lines).
    pub fn start_with(spec: &SourceSpec, gate: &GateConfig) -> Result<Self, SourceError> {
        let max_jump_s = gate.max_time_jump_s;
        let (tx, rx) = bounded(QUEUE);
        let overflow = Arc::new(AtomicU64::new(0));
        let finished = Arc::new(AtomicBool::new(false));
        let stop = Arc::new(AtomicBool::new(false));
        let (o, f, s) = (overflow.clone(), finished.clone(), stop.clone());
        let thread = match spec {
            SourceSpec::Udp(addr) => {
                let socket = UdpSocket::bind(addr).map_err(|source| SourceError::Bind { addr: *addr, source })?;
                socket.set_read_timeout(Some(Duration::from_millis(50))).map_err(|source| SourceError::Bind { addr: *addr, source })?;
                std::thread::spawn(move || {
                    let mut buf = vec![0u8; 65536];
                    while !s.load(Ordering::Relaxed) {
                        if let Ok((n, _)) = socket.recv_from(&mut buf) {
                            for line in split_lines(&buf[..n]) {
                                offer(&tx, &o, line);
                            }
                        }
                    }
                })
            }
            SourceSpec::Stdin => std::thread::spawn(move || {
                read_lines(std::io::stdin().lock(), &tx, &o, &s);
                f.store(true, Ordering::Relaxed);
            }),
            SourceSpec::File(path) => {
                let bytes = std::fs::read(path).map_err(|source| SourceError::File { path: path.clone(), source })?;
                std::thread::spawn(move || {
                    replay(&bytes, max_jump_s, &tx, &o, &s);
                    f.store(true, Ordering::Relaxed);
                })
            }
        };
        Ok(Self { lines: rx, overflow, finished, stop, thread: Some(thread) })
    }

    /// True when a file or stdin source has delivered its last line and the
    /// loop has taken it (a UDP source never finishes).
    pub fn is_finished(&self) -> bool {
        self.finished.load(Ordering::Relaxed) && self.lines.is_empty()
    }
}

/// Sends the lines of `bytes` at their frames' pace: a frame leaves when its
/// `t` is due on the stream's [`Timeline`] (relative to the first frame of
/// its base), waiting at most `max_jump_s` past the previous frame; a frame
/// that jumps further (or back), and lines that are not frames, go at once,
/// so the gate counts them. The replay's timeline follows the gate's rule
/// with the arrival times the replay makes, so a clock reset in the file
/// re-bases both.
fn replay(bytes: &[u8], max_jump_s: f64, tx: &Sender<Received>, overflow: &AtomicU64, stop: &AtomicBool) {
    let start = Instant::now();
    let mut timeline = Timeline::new(max_jump_s);
    for raw in split_lines(bytes) {
        if stop.load(Ordering::Relaxed) {
            return;
        }
        let Some(received) = Received::decode(raw, Instant::now()) else { continue };
        let Some(frame) = received.line.as_deref().ok().and_then(|l| LandmarkFrame::parse(l).ok()) else {
            send(tx, overflow, received);
            continue;
        };
        if let Some(due) = timeline.due(frame.t) {
            let due = start + Duration::from_secs_f64(due.max(0.0));
            while Instant::now() < due {
                if stop.load(Ordering::Relaxed) {
                    return;
                }
                std::thread::sleep((due - Instant::now()).min(Duration::from_millis(20)));
            }
        }
        let at = Instant::now();
        let arrival = at.duration_since(start).as_secs_f64();
        timeline.commit(timeline.classify(frame.t, arrival), frame.t, arrival);
        send(tx, overflow, Received { at, ..received });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::teleop::landmarks::Handedness;
    use nalgebra::Vector3;

    fn line(t: f64) -> String {
        LandmarkFrame { t, hand: Handedness::Right, score: 1.0, points: [Vector3::new(0.0, 1.0, 2.0); 21] }.to_json()
    }

    #[test]
    fn specs_parse() {
        assert_eq!(SourceSpec::parse("-").expect("stdin"), SourceSpec::Stdin);
        assert_eq!(SourceSpec::parse("udp://127.0.0.1:5005").expect("udp"), SourceSpec::Udp("127.0.0.1:5005".parse().expect("addr")));
        assert!(SourceSpec::parse("udp://nonsense").is_err());
        assert_eq!(SourceSpec::parse("a.jsonl").expect("file"), SourceSpec::File("a.jsonl".into()));
    }

    #[test]
    fn a_file_is_replayed_at_its_frames_pace() {
        let dir = std::env::temp_dir().join(format!("tacsushi-landmarks-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join("l.jsonl");
        std::fs::write(&path, format!("{}\n{}\ngarbage\n{}\n", line(10.0), line(10.1), line(10.3))).expect("write");
        let src = LandmarkSource::start(&SourceSpec::File(path.clone())).expect("start");
        let got: Vec<Received> = (0..4).map(|_| src.lines.recv_timeout(Duration::from_secs(5)).expect("line")).collect();
        let span = got[3].at - got[0].at;
        assert!(span >= Duration::from_millis(290) && span < Duration::from_secs(2), "{span:?}");
        assert_eq!(got[2].line.as_deref(), Ok("garbage"));
        std::fs::remove_dir_all(dir).ok();
        assert!(LandmarkSource::start(&SourceSpec::File(path)).is_err());
    }

    #[test]
    fn udp_datagrams_arrive_as_lines() {
        let probe = UdpSocket::bind("127.0.0.1:0").expect("bind");
        let addr = probe.local_addr().expect("addr");
        drop(probe);
        let src = LandmarkSource::start(&SourceSpec::Udp(addr)).expect("start");
        let tx = UdpSocket::bind("127.0.0.1:0").expect("bind");
        tx.send_to(format!("{}\n{}", line(1.0), line(1.1)).as_bytes(), addr).expect("send");
        let a = src.lines.recv_timeout(Duration::from_secs(5)).expect("first");
        let b = src.lines.recv_timeout(Duration::from_secs(5)).expect("second");
        assert!(
            LandmarkFrame::parse(a.line.as_deref().expect("utf-8")).is_ok()
                && LandmarkFrame::parse(b.line.as_deref().expect("utf-8")).is_ok()
        );
    }

    fn temp_file(name: &str, bytes: &[u8]) -> (PathBuf, PathBuf) {
        let dir = std::env::temp_dir().join(format!("tacsushi-landmarks-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join("l.jsonl");
        std::fs::write(&path, bytes).expect("write");
        (dir, path)
    }

    /// A line dated 1e6 s ahead does not make the replay wait for it (it used
    /// to wait up to an hour): it goes at once, and the frames after it keep
    /// the file's pace.
    #[test]
    fn a_far_future_line_does_not_stall_the_replay() {
        let text = format!("{}\n{}\n{}\n{}\n", line(10.0), line(1e6), line(10.1), line(10.2));
        let (dir, path) = temp_file("jump", text.as_bytes());
        let src = LandmarkSource::start(&SourceSpec::File(path)).expect("start");
        let got: Vec<Received> =
            (0..4).map(|k| src.lines.recv_timeout(Duration::from_secs(5)).unwrap_or_else(|_| panic!("line {k}"))).collect();
        let span = got[3].at - got[0].at;
        assert!(span >= Duration::from_millis(190) && span < Duration::from_secs(2), "{span:?}");
        std::fs::remove_dir_all(dir).ok();
    }

    /// An undecodable byte ends neither a file nor a datagram: each line is
    /// decoded on its own, and the bad one is still handed on (the gate counts it).
    #[test]
    fn a_line_that_is_not_utf8_is_handed_on_and_the_lines_after_it_too() {
        let mut bytes = format!("{}\n", line(10.0)).into_bytes();
        bytes.extend_from_slice(b"{\"v\":1,\xff\xfe}\n");
        bytes.extend_from_slice(format!("{}\r\n{}\n", line(10.05), line(10.1)).as_bytes());
        let (dir, path) = temp_file("utf8", &bytes);
        let src = LandmarkSource::start(&SourceSpec::File(path)).expect("a file with a bad byte still starts");
        let got: Vec<Received> =
            (0..4).map(|k| src.lines.recv_timeout(Duration::from_secs(5)).unwrap_or_else(|_| panic!("line {k}"))).collect();
        check_bad_second(&got);
        std::fs::remove_dir_all(dir).ok();
        // The same bytes in one datagram.
        let probe = UdpSocket::bind("127.0.0.1:0").expect("bind");
        let addr = probe.local_addr().expect("addr");
        drop(probe);
        let src = LandmarkSource::start(&SourceSpec::Udp(addr)).expect("start");
        UdpSocket::bind("127.0.0.1:0").expect("bind").send_to(&bytes, addr).expect("send");
        let got: Vec<Received> =
            (0..4).map(|k| src.lines.recv_timeout(Duration::from_secs(5)).unwrap_or_else(|_| panic!("udp line {k}"))).collect();
        check_bad_second(&got);
        // And on stdin (its loop, on a reader): read to the end, every line counted.
        let (tx, rx) = bounded(QUEUE);
        let overflow = AtomicU64::new(0);
        read_lines(std::io::Cursor::new(&bytes), &tx, &overflow, &AtomicBool::new(false));
        let got: Vec<Received> = rx.try_iter().collect();
        assert_eq!(got.len(), 4, "{got:?}");
        check_bad_second(&got);
    }

    fn check_bad_second(got: &[Received]) {
        assert!(got[1].line.is_err(), "{:?}", got[1].line);
        for k in [0, 2, 3] {
            let text = got[k].line.as_deref().unwrap_or_else(|e| panic!("line {k}: {e}"));
            assert!(LandmarkFrame::parse(text).is_ok(), "line {k}: {text}");
        }
    }

    /// A clock reset in a file: the replay sends the new clock's first frame
    /// at once and keeps the pace of the frames after it (no wait for the
    /// old clock to come round again, no burst).
    #[test]
    fn a_clock_reset_in_a_file_keeps_the_pace() {
        let text = format!("{}\n{}\n{}\n{}\n{}\n", line(500.0), line(500.1), line(3.0), line(3.1), line(3.3));
        let (dir, path) = temp_file("reset", text.as_bytes());
        let src = LandmarkSource::start(&SourceSpec::File(path)).expect("start");
        let got: Vec<Received> =
            (0..5).map(|k| src.lines.recv_timeout(Duration::from_secs(5)).unwrap_or_else(|_| panic!("line {k}"))).collect();
        // 0.1 s on the old clock, then the new one: at once, 0.1 s, 0.2 s more.
        let span = got[4].at - got[0].at;
        assert!(span >= Duration::from_millis(390) && span < Duration::from_secs(2), "{span:?}");
        assert!(got[4].at - got[2].at >= Duration::from_millis(290), "{:?}", got[4].at - got[2].at);
        std::fs::remove_dir_all(dir).ok();
    }
}
