//! An answer holds its memory reservation until it has been sent, not only until it has been
//! serialised: a handler puts the answer's [`Reservation`] in the response's extensions
//! ([`with_reservation`]), and each transport's outermost layer moves it into the body
//! ([`hold`]), which lets it go when the connection has taken the body's last frame, or when
//! the connection is gone. The body is cut into frames of at most [`FRAME`] bytes, so the
//! last one is taken when nearly all of the answer has been written: hyper's HTTP/1 writer
//! buffers a few hundred KiB ahead, and HTTP/2 sends only within the client's window.

use std::pin::Pin;
use std::task::{Context, Poll, ready};

use axum::http::Response;
use axum::response::IntoResponse;
use bytes::Bytes;
use http_body::{Body, Frame, SizeHint};

use crate::engine::budget::Reservation;

/// Largest frame a held body hands to the connection.
pub const FRAME: usize = 64 << 10;

/// `answer` as a response that holds `reservation` until it has been sent.
pub fn with_reservation(
    reservation: Reservation,
    answer: impl IntoResponse,
) -> axum::response::Response {
    let mut resp = answer.into_response();
    resp.extensions_mut().insert(reservation);
    resp
}

/// Moves a response's reservation (if it has one) into its body.
pub fn hold<B>(mut resp: Response<B>) -> Response<HeldBody<B>> {
    let reservation = resp.extensions_mut().remove::<Reservation>();
    resp.map(|inner| HeldBody {
        inner,
        rest: Bytes::new(),
        reservation,
    })
}

/// [`hold`] for an HTTP answer; one without a reservation is passed through as it is (no
/// second boxed body per request).
pub fn hold_http(resp: axum::response::Response) -> axum::response::Response {
    if resp.extensions().get::<Reservation>().is_none() {
        return resp;
    }
    hold(resp).map(axum::body::Body::new)
}

/// A body in frames of at most [`FRAME`] bytes that holds a reservation until its end.
pub struct HeldBody<B> {
    inner: B,
    /// What is left of the inner body's current data frame.
    rest: Bytes,
    reservation: Option<Reservation>,
}

impl<B> HeldBody<B> {
    /// Whether the body still holds a reservation.
    pub fn holds(&self) -> bool {
        self.reservation.is_some()
    }
}

impl<B: Body<Data = Bytes> + Unpin> Body for HeldBody<B> {
    type Data = Bytes;
    type Error = B::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Bytes>, B::Error>>> {
        let this = &mut *self;
        if this.rest.is_empty() {
            match ready!(Pin::new(&mut this.inner).poll_frame(cx)) {
                Some(Ok(frame)) => match frame.into_data() {
                    Ok(data) => this.rest = data,
                    Err(trailers) => return Poll::Ready(Some(Ok(trailers))),
                },
                end => {
                    this.reservation = None;
                    return Poll::Ready(end);
                }
            }
        }
        let n = this.rest.len().min(FRAME);
        Poll::Ready(Some(Ok(Frame::data(this.rest.split_to(n)))))
    }

    fn is_end_stream(&self) -> bool {
        self.rest.is_empty() && self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        let inner = self.inner.size_hint();
        let rest = self.rest.len() as u64;
        let mut hint = SizeHint::new();
        hint.set_lower(inner.lower() + rest);
        if let Some(upper) = inner.upper() {
            hint.set_upper(upper + rest);
        }
        hint
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use http_body_util::{BodyExt, Full};

    use super::*;
    use crate::engine::budget::MemoryBudget;

    #[tokio::test]
    async fn the_reservation_is_held_until_the_last_frame_is_taken() {
        let budget = Arc::new(MemoryBudget::new(1 << 20));
        let reservation = budget
            .reserve(512 << 10, None, crate::engine::priority::Priority::TOP)
            .await
            .unwrap();
        let answer = vec![7u8; 3 * FRAME + 10];
        let resp = hold(with_reservation(reservation, answer.clone()));
        let mut body = resp.into_body();
        assert_eq!(body.size_hint().exact(), Some(answer.len() as u64));
        let mut sent = Vec::new();
        while let Some(frame) = body.frame().await {
            assert_eq!(budget.in_use(), 512 << 10, "held while frames remain");
            let data = frame.unwrap().into_data().unwrap();
            assert!(data.len() <= FRAME);
            sent.extend_from_slice(&data);
        }
        assert_eq!(sent, answer);
        assert!(!body.holds());
        assert_eq!(budget.in_use(), 0, "released at the end");
    }

    #[tokio::test]
    async fn a_body_dropped_unsent_releases_it() {
        let budget = Arc::new(MemoryBudget::new(1 << 20));
        let reservation = budget
            .reserve(100 << 10, None, crate::engine::priority::Priority::TOP)
            .await
            .unwrap();
        let mut resp = Response::new(Full::new(Bytes::from(vec![1u8; 2 * FRAME])));
        resp.extensions_mut().insert(reservation);
        let mut body = hold(resp).into_body();
        body.frame().await.unwrap().unwrap();
        assert_eq!(budget.in_use(), 100 << 10);
        drop(body);
        assert_eq!(budget.in_use(), 0);
    }
}
