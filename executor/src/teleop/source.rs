//! Where landmark lines come from: a UDP socket, stdin, or a recorded file
//! replayed at its own pace. Each source runs on its own thread and hands
//! `(line, arrival)` pairs to the teleop loop through a bounded channel, so a
//! stalled tracker or a flood of datagrams never blocks the servo loop (a
//! full channel drops the newest line and counts it as stale).

use std::io::BufRead;
use std::net::{SocketAddr, UdpSocket};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender, TrySendError, bounded};
use thiserror::Error;

use super::landmarks::LandmarkFrame;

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

/// A received line and when it arrived (this machine's clock).
#[derive(Debug, Clone)]
pub struct Received {
    /// The line, without its newline.
    pub line: String,
    /// Arrival time.
    pub at: Instant,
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

fn offer(tx: &Sender<Received>, overflow: &AtomicU64, line: &str) {
    let item = Received { line: line.trim_end().to_owned(), at: Instant::now() };
    if item.line.is_empty() {
        return;
    }
    if let Err(TrySendError::Full(_)) = tx.try_send(item) {
        overflow.fetch_add(1, Ordering::Relaxed);
    }
}

impl LandmarkSource {
    /// Starts the source's thread.
    pub fn start(spec: &SourceSpec) -> Result<Self, SourceError> {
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
                            for line in String::from_utf8_lossy(&buf[..n]).lines() {
                                offer(&tx, &o, line);
                            }
                        }
                    }
                })
            }
            SourceSpec::Stdin => std::thread::spawn(move || {
                for line in std::io::stdin().lock().lines() {
                    match line {
                        Ok(line) if !s.load(Ordering::Relaxed) => offer(&tx, &o, &line),
                        _ => break,
                    }
                }
                f.store(true, Ordering::Relaxed);
            }),
            SourceSpec::File(path) => {
                let text = std::fs::read_to_string(path).map_err(|source| SourceError::File { path: path.clone(), source })?;
                std::thread::spawn(move || {
                    replay(&text, &tx, &o, &s);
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

/// Sends `text`'s lines at their frames' pace: each line leaves when its
/// `t` is due relative to the first frame (lines that are not frames go at
/// once, so the gate counts them).
fn replay(text: &str, tx: &Sender<Received>, overflow: &AtomicU64, stop: &AtomicBool) {
    let start = Instant::now();
    let mut first: Option<f64> = None;
    for line in text.lines() {
        if stop.load(Ordering::Relaxed) {
            return;
        }
        if let Ok(frame) = LandmarkFrame::parse(line) {
            let t0 = *first.get_or_insert(frame.t);
            let due = start + Duration::from_secs_f64((frame.t - t0).clamp(0.0, 3600.0));
            while Instant::now() < due {
                if stop.load(Ordering::Relaxed) {
                    return;
                }
                std::thread::sleep((due - Instant::now()).min(Duration::from_millis(20)));
            }
        }
        offer(tx, overflow, line);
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
        assert_eq!(got[2].line, "garbage");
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
        assert!(LandmarkFrame::parse(&a.line).is_ok() && LandmarkFrame::parse(&b.line).is_ok());
    }
}
