//! The transport part of the serving CPU per request, measured at start-up
//! (issue #26; it was a constant, [`TRANSPORT_CPU_PER_REQUEST`]): before the
//! schedule is measured, the server sends itself Predict calls over loopback
//! with an observation of the package's wire size (raw RGB8 frames, full
//! tactile window) and reads the CPU its gRPC threads spent on them. The model
//! is not loaded yet, so each call is received, decoded and answered
//! UNAVAILABLE: HTTP/2, the body on the socket, protobuf decoding and a reply,
//! without preprocessing (measured on its own) or inference. The calls run on
//! a thread of their own; the CPU of every other thread of the process is
//! read (nothing else computes yet: the model's sessions are not loaded; in
//! a process that runs more than the server, such as a test binary, the
//! figure also holds whatever the rest did meanwhile).
//! The calls carry [`PROBE_HEADER`]; the service answers them without
//! counting them in `tacsushi_requests_total` (they are the server's, not a
//! client's) and marks its answer with the header, so that only calls the
//! server answered count: a round with a call that failed or took longer
//! than [`CALL_TIMEOUT`] is dropped.

use std::net::SocketAddr;
use std::time::Duration;

use tacsushi_model::ModelPackage;
#[cfg(doc)]
use tacsushi_model::schedule::TRANSPORT_CPU_PER_REQUEST;
use tacsushi_proto::v1::policy_client::PolicyClient;
use tacsushi_proto::v1::{Image, ImageEncoding, Observation, PredictRequest};

/// Calls per round, and rounds (the median round is the figure: a busy
/// moment on the host skews one round, not the figure).
const CALLS: usize = 60;
const ROUNDS: usize = 3;

/// The longest one call may take: a call that takes longer (or fails) drops
/// its round, so that a stuck transport delays start-up by seconds at most.
pub(crate) const CALL_TIMEOUT: Duration = Duration::from_secs(1);

/// Metadata key of the measuring calls, and of the service's answer to them
/// while it warms up (value [`PROBE_ANSWERED`]).
pub(crate) const PROBE_HEADER: &str = "x-tacsushi-transport-probe";
/// [`PROBE_HEADER`]'s value in the service's answer.
pub(crate) const PROBE_ANSWERED: &str = "answered";

/// The CPU per call of the server's gRPC threads on loopback Predict calls to
/// `addr` (see the module doc), or `None` when it cannot be measured (not
/// Linux, or the calls failed to connect); the caller then keeps
/// [`TRANSPORT_CPU_PER_REQUEST`]. Blocking: run it off the async runtime.
pub fn measure(addr: SocketAddr, package: &ModelPackage, max_message: usize) -> Option<Duration> {
    let request = PredictRequest { observation: Some(observation(package)) };
    let thread = std::thread::Builder::new().name("tacsushi-xport".into()).spawn(move || {
        let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().ok()?;
        runtime.block_on(rounds(addr, request, max_message))
    });
    thread.ok()?.join().ok().flatten()
}

async fn rounds(addr: SocketAddr, request: PredictRequest, max_message: usize) -> Option<Duration> {
    // This thread's id: its own CPU (the client's) is not the server's.
    let me = std::fs::read_link("/proc/thread-self").ok()?.file_name()?.to_owned();
    let server_cpu = || others_cpu(&me);
    let endpoint = tonic::transport::Endpoint::from_shared(format!("http://{addr}")).ok()?.connect_timeout(Duration::from_secs(2));
    let channel = endpoint.connect().await.ok()?;
    let mut client = PolicyClient::new(channel).max_encoding_message_size(max_message);
    // One untimed call: the connection's set-up is not a request's cost. A
    // server that does not answer it is not measured at all.
    if !answered(&mut client, &request).await {
        return None;
    }
    let mut per_call = Vec::with_capacity(ROUNDS);
    'rounds: for _ in 0..ROUNDS {
        let before = server_cpu()?;
        for _ in 0..CALLS {
            if !answered(&mut client, &request).await {
                continue 'rounds;
            }
        }
        let after = server_cpu()?;
        per_call.push(after.saturating_sub(before) / CALLS as u32);
    }
    per_call.sort_unstable();
    per_call.get(per_call.len() / 2).copied().filter(|d| !d.is_zero())
}

/// One measuring call: whether the server answered it (UNAVAILABLE, marked
/// with [`PROBE_HEADER`]: the point is the CPU it took) within [`CALL_TIMEOUT`].
async fn answered(client: &mut PolicyClient<tonic::transport::Channel>, request: &PredictRequest) -> bool {
    let mut call = tonic::Request::new(request.clone());
    call.metadata_mut().insert(PROBE_HEADER, tonic::metadata::MetadataValue::from_static("1"));
    match tokio::time::timeout(CALL_TIMEOUT, client.predict(call)).await {
        Ok(Err(status)) => is_probe_answer(&status),
        Ok(Ok(_)) | Err(_) => false,
    }
}

/// Whether `status` is the service's answer to a measuring call (not a
/// transport error, which is UNAVAILABLE too).
fn is_probe_answer(status: &tonic::Status) -> bool {
    status.code() == tonic::Code::Unavailable && status.metadata().get(PROBE_HEADER).is_some_and(|v| v == PROBE_ANSWERED)
}

/// CPU so far of every thread of the process but `me` (Linux `schedstat`;
/// `None` elsewhere). Read between calls, while the server's threads are
/// idle, so that their clocks are current.
fn others_cpu(me: &std::ffi::OsStr) -> Option<Duration> {
    let mut total = 0u64;
    let mut seen = false;
    for entry in std::fs::read_dir("/proc/self/task").ok()?.flatten() {
        if entry.file_name() == me {
            continue;
        }
        let stat = std::fs::read_to_string(entry.path().join("schedstat")).unwrap_or_default();
        if let Some(ns) = stat.split_whitespace().next().and_then(|v| v.parse::<u64>().ok()) {
            total += ns;
            seen = true;
        }
    }
    seen.then(|| Duration::from_nanos(total))
}

/// An observation of the package's wire size: every camera as raw RGB8 at its
/// size, the joints, a full tactile window with its timestamps.
fn observation(package: &ModelPackage) -> Observation {
    let window = package.tactile().window().max(1);
    let images = package
        .cameras()
        .iter()
        .map(|c| Image {
            camera: c.name.clone(),
            encoding: ImageEncoding::Rgb8 as i32,
            width: c.width,
            height: c.height,
            data: vec![128; c.width as usize * c.height as usize * 3],
        })
        .collect();
    Observation {
        step_index: 0,
        timestamp_ns: 0,
        instruction: "roll the nori over the rice".into(),
        joint_positions: vec![0.0; package.manifest().robot.joint_names.len()],
        tactile: vec![0.0; package.tactile().channels() * window],
        images,
        tactile_timestamps_ns: (0..window as u64).collect(),
    }
}
