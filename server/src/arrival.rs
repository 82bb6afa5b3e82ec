//! When a call's headers and the last frame of its request body arrived.
//!
//! A `Predict` carries a camera image, about 40 KiB: the client sends it after
//! the headers, and tonic hands the handler the decoded message only once the
//! whole body is in. The time between the headers and the body's last frame is
//! the wire (the client encoding and sending, paced by it and the network), not
//! the server's work, so [`Arrival`] keeps both instants: the deadline counts
//! from the headers (as tonic's own timer does), while `StageDurations` reports
//! the body's time on the wire as `receive_us` and leaves `outside_us` to the
//! server's own time.

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use http_body::{Body, Frame, SizeHint};
use tonic::codegen::{Service, http};
use tonic::server::NamedService;

/// A call's arrival, put in its request's extensions by [`Stamped`].
#[derive(Debug, Clone)]
pub struct Arrival {
    /// When the headers reached the service.
    pub headers: Instant,
    /// Nanoseconds from `headers` to the latest data frame of the body handed
    /// to the decoder (0: none yet).
    last_data: Arc<AtomicU64>,
}

impl Arrival {
    /// Time from the headers to the body's last data frame so far: for a
    /// unary call read by its handler, the whole body.
    pub fn body_time(&self) -> Duration {
        Duration::from_nanos(self.last_data.load(Ordering::Relaxed))
    }
}

/// The arrival of `request`; a request that did not pass through [`Stamped`]
/// (none in the server) counts as arriving whole, now.
pub fn of<T>(request: &tonic::Request<T>) -> Arrival {
    request.extensions().get::<Arrival>().cloned().unwrap_or_else(|| Arrival { headers: Instant::now(), last_data: Arc::default() })
}

/// A service wrapper that stamps each call's [`Arrival`]: the headers on the
/// call, the body's data frames as the decoder reads them.
#[derive(Debug, Clone)]
pub struct Stamped<S> {
    inner: S,
}

impl<S> Stamped<S> {
    pub fn new(inner: S) -> Self {
        Self { inner }
    }
}

impl<S: NamedService> NamedService for Stamped<S> {
    const NAME: &'static str = S::NAME;
}

impl<S, B> Service<http::Request<B>> for Stamped<S>
where
    S: Service<http::Request<StampedBody<B>>>,
{
    type Response = S::Response;
    type Error = S::Error;
    type Future = S::Future;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: http::Request<B>) -> Self::Future {
        let arrival = Arrival { headers: Instant::now(), last_data: Arc::default() };
        let (mut parts, body) = request.into_parts();
        let body = StampedBody { inner: body, headers: arrival.headers, last_data: arrival.last_data.clone() };
        parts.extensions.insert(arrival);
        self.inner.call(http::Request::from_parts(parts, body))
    }
}

/// A request body that records when each of its data frames is read.
#[derive(Debug)]
pub struct StampedBody<B> {
    inner: B,
    headers: Instant,
    last_data: Arc<AtomicU64>,
}

impl<B: Body + Unpin> Body for StampedBody<B> {
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let polled = Pin::new(&mut self.inner).poll_frame(cx);
        if let Poll::Ready(Some(Ok(frame))) = &polled
            && frame.is_data()
        {
            let ns = self.headers.elapsed().as_nanos().min(u64::MAX as u128) as u64;
            self.last_data.store(ns.max(1), Ordering::Relaxed);
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::future::poll_fn;
    use tonic::codegen::Bytes;

    /// A body of two data frames, handed out one per poll, then trailers.
    struct TwoFrames(Vec<Frame<Bytes>>);

    impl Body for TwoFrames {
        type Data = Bytes;
        type Error = std::convert::Infallible;
        fn poll_frame(mut self: Pin<&mut Self>, _: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
            Poll::Ready(if self.0.is_empty() { None } else { Some(Ok(self.0.remove(0))) })
        }
    }

    #[tokio::test]
    async fn the_body_time_is_the_last_data_frame_not_the_trailers() {
        let frames =
            vec![Frame::data(Bytes::from_static(b"a")), Frame::data(Bytes::from_static(b"b")), Frame::trailers(http::HeaderMap::new())];
        let arrival = Arrival { headers: Instant::now(), last_data: Arc::default() };
        let mut body = StampedBody { inner: TwoFrames(frames), headers: arrival.headers, last_data: arrival.last_data.clone() };
        assert_eq!(arrival.body_time(), Duration::ZERO, "no frame read yet");
        poll_fn(|cx| Pin::new(&mut body).poll_frame(cx)).await;
        std::thread::sleep(Duration::from_millis(20));
        poll_fn(|cx| Pin::new(&mut body).poll_frame(cx)).await;
        let second = arrival.body_time();
        assert!(second >= Duration::from_millis(20), "stamped at the second frame: {second:?}");
        std::thread::sleep(Duration::from_millis(20));
        poll_fn(|cx| Pin::new(&mut body).poll_frame(cx)).await; // trailers
        poll_fn(|cx| Pin::new(&mut body).poll_frame(cx)).await; // end
        assert_eq!(arrival.body_time(), second, "trailers and the end are not data");
    }
}
