//! Reading request bodies, so that slow or large uploads cannot hurt anyone else.
//!
//! A body is read before the request takes a queue place: a client trickling its upload holds
//! nothing but its connection and the bytes it has sent. What bodies may hold in memory at
//! once is bounded across all requests (each request reserves its declared length, or the
//! per-body limit when it declares none, before reading), and a body must arrive within the
//! longest deadline a request may ask for.

use std::sync::Arc;
use std::time::{Duration, Instant};

use axum::body::{to_bytes, Body, Bytes};
use axum::http::{header, HeaderMap};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use super::problem::ApiError;

/// Budget accounting is in KiB, so the semaphore's permit count stays small.
const UNIT: usize = 1024;

pub struct BodyBudget {
    permits: Arc<Semaphore>,
    max_body_bytes: usize,
    retry_after_s: u64,
}

/// Memory reserved for one body while it is read and handled.
pub struct BodyPermit {
    _permit: OwnedSemaphorePermit,
}

impl BodyBudget {
    pub fn new(total_bytes: usize, max_body_bytes: usize, retry_after_s: u64) -> Self {
        Self {
            permits: Arc::new(Semaphore::new(total_bytes.div_ceil(UNIT))),
            max_body_bytes,
            retry_after_s,
        }
    }

    /// Reserves room for the body a request declares (at most the per-body limit, where the
    /// read stops with 413; refusing earlier would close the connection under a client still
    /// sending), or 503 when the bodies already in flight leave no room.
    pub fn admit(&self, headers: &HeaderMap) -> Result<BodyPermit, ApiError> {
        let declared = headers
            .get(header::CONTENT_LENGTH)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.trim().parse::<usize>().ok());
        let bytes = declared
            .unwrap_or(self.max_body_bytes)
            .clamp(1, self.max_body_bytes);
        let units = u32::try_from(bytes.div_ceil(UNIT)).unwrap_or(u32::MAX);
        match Arc::clone(&self.permits).try_acquire_many_owned(units) {
            Ok(permit) => Ok(BodyPermit { _permit: permit }),
            Err(_) => Err(ApiError::BodyBudget {
                retry_after_s: self.retry_after_s,
            }),
        }
    }

    /// Bytes of budget left (for tests and diagnostics).
    pub fn available_bytes(&self) -> usize {
        self.permits.available_permits() * UNIT
    }
}

/// Bounds the time a request may take to send its body: the longest deadline a request may
/// ask for (a body that takes longer could not be answered in time anyway).
pub async fn within<T>(
    limit: Duration,
    received: Instant,
    read: impl std::future::Future<Output = Result<T, ApiError>>,
) -> Result<T, ApiError> {
    match tokio::time::timeout_at((received + limit).into(), read).await {
        Ok(result) => result,
        Err(_) => Err(ApiError::BodyTimeout {
            seconds: limit.as_secs(),
        }),
    }
}

/// Reads a whole body up to `limit` bytes: 413 past the limit, 400 when the body breaks off.
pub async fn read_to_limit(body: Body, limit: usize) -> Result<Bytes, ApiError> {
    to_bytes(body, limit).await.map_err(|e| {
        if over_limit(&e) {
            ApiError::too_large("body", format!("the body exceeds {limit} bytes"))
        } else {
            ApiError::Malformed {
                detail: format!("the body could not be read: {e}"),
            }
        }
    })
}

/// Whether a body error is the length limit (http-body's `LengthLimitError`, somewhere in the
/// error's source chain) rather than a transport failure.
fn over_limit(e: &axum::Error) -> bool {
    let mut source: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(err) = source {
        if err.to_string() == "length limit exceeded" {
            return true;
        }
        source = err.source();
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderValue;

    fn declaring(len: usize) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(header::CONTENT_LENGTH, HeaderValue::from(len));
        h
    }

    #[test]
    fn bodies_share_a_bounded_budget() {
        let budget = BodyBudget::new(10 * UNIT, 8 * UNIT, 1);
        let a = budget.admit(&declaring(6 * UNIT)).unwrap();
        // 4 KiB left: a 6 KiB body waits for room, so it is refused now.
        assert!(matches!(
            budget.admit(&declaring(6 * UNIT)),
            Err(ApiError::BodyBudget { .. })
        ));
        // No length declared: the per-body limit (8 KiB) is reserved.
        assert!(budget.admit(&HeaderMap::new()).is_err());
        drop(a);
        assert_eq!(budget.available_bytes(), 10 * UNIT);
        assert!(budget.admit(&HeaderMap::new()).is_ok());
    }

    #[test]
    fn a_declared_length_over_the_limit_reserves_only_the_limit() {
        let budget = BodyBudget::new(16 * UNIT, 8 * UNIT, 1);
        let _a = budget.admit(&declaring(1000 * UNIT)).unwrap();
        assert_eq!(budget.available_bytes(), 8 * UNIT);
    }

    #[tokio::test]
    async fn a_long_body_is_413_and_a_broken_one_400() {
        let err = read_to_limit(Body::from(vec![0u8; 100]), 10)
            .await
            .unwrap_err();
        assert_eq!(err.status(), 413);
        let broken = futures::stream::iter(vec![
            Ok::<_, std::io::Error>(Bytes::from_static(b"{\"a\"")),
            Err(std::io::Error::new(
                std::io::ErrorKind::ConnectionReset,
                "reset",
            )),
        ]);
        let err = read_to_limit(Body::from_stream(broken), 1000)
            .await
            .unwrap_err();
        assert_eq!(err.status(), 400, "{err:?}");
    }
}
