//! The one mapping from errors to HTTP answers: RFC 9457 `application/problem+json`, with
//! an `errors` member that names each bad field by JSON pointer. 5xx bodies say nothing of
//! the cause; the cause chain is logged once, here.

use crate::ingest::IngestError;
use crate::store::StoreError;
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use pvfleet_core::report::{ProblemKind, Rejection};

/// An error answer.
#[derive(Debug)]
pub enum ApiError {
    /// 401: no, malformed, unknown, revoked or expired token.
    Unauthorized,
    /// 403: the token may not do this.
    Forbidden(String),
    /// 404.
    NotFound(String),
    /// 409.
    Conflict(String),
    /// 412: an `If-Match` that no longer names the resource.
    PreconditionFailed(String),
    /// 413.
    TooLarge(usize),
    /// 415.
    UnsupportedMediaType(String),
    /// 400: a request that is not even a report (bad gzip, bad JSON body of an admin call).
    BadRequest(String),
    /// 422 with per-field problems of a report.
    Invalid(Rejection),
    /// 422 with per-field problems of a request's query or body (pointers into the query
    /// parameters as an object, or into the body).
    InvalidRequest(Rejection),
    /// 408: the request (its body included) took longer than the request timeout.
    Timeout(std::time::Duration),
    /// 429: the client's request rate is over its limit; retry after this many seconds.
    TooManyRequests(u64),
    /// 503: a dependency is down; retry later.
    Unavailable(String),
    /// 500.
    Internal(String),
}

impl ApiError {
    /// A 422 naming one bad field of the request.
    pub fn field(pointer: &str, kind: ProblemKind, message: impl Into<String>) -> ApiError {
        ApiError::InvalidRequest(Rejection {
            problems: vec![pvfleet_core::report::Problem {
                pointer: pointer.to_string(),
                message: message.into(),
                kind,
            }],
        })
    }
}

impl From<crate::admin::AdminError> for ApiError {
    fn from(e: crate::admin::AdminError) -> Self {
        use crate::admin::AdminError as A;
        match e {
            A::Field {
                pointer,
                kind,
                message,
            } => ApiError::field(&pointer, kind, message),
            A::Store(e) => e.into(),
            other @ A::Randomness(_) => ApiError::Internal(other.to_string()),
        }
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NotFound(m) => ApiError::NotFound(m),
            StoreError::Conflict(m) => ApiError::Conflict(m),
            StoreError::Connect { .. } | StoreError::Busy(_) => {
                ApiError::Unavailable(e.to_string())
            }
            StoreError::Query { ref source, .. }
                if matches!(
                    source,
                    sqlx::Error::PoolTimedOut | sqlx::Error::Io(_) | sqlx::Error::PoolClosed
                ) =>
            {
                ApiError::Unavailable(e.to_string())
            }
            other => ApiError::Internal(other.to_string()),
        }
    }
}

impl From<IngestError> for ApiError {
    fn from(e: IngestError) -> Self {
        match e {
            IngestError::Invalid(r) if r.primary_kind() == ProblemKind::TooLarge => {
                ApiError::TooLarge(0)
            }
            IngestError::Invalid(r) => ApiError::Invalid(r),
            IngestError::Forbidden(m) => ApiError::Forbidden(m),
            e @ IngestError::Conflict { .. } => ApiError::Conflict(e.to_string()),
            IngestError::Store(s) => s.into(),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let (status, title, detail, errors) = match self {
            ApiError::Unauthorized => (
                StatusCode::UNAUTHORIZED,
                "Unauthorized",
                "a valid bearer token is required: Authorization: Bearer pvf_…".to_string(),
                None,
            ),
            ApiError::Forbidden(m) => (StatusCode::FORBIDDEN, "Forbidden", m, None),
            ApiError::NotFound(m) => (StatusCode::NOT_FOUND, "Not found", m, None),
            ApiError::Conflict(m) => (StatusCode::CONFLICT, "Conflict", m, None),
            ApiError::PreconditionFailed(m) => {
                (StatusCode::PRECONDITION_FAILED, "Precondition failed", m, None)
            }
            ApiError::TooLarge(limit) => (
                StatusCode::PAYLOAD_TOO_LARGE,
                "Payload too large",
                if limit > 0 {
                    format!("the body is larger than the limit of {limit} bytes")
                } else {
                    "the body is larger than the configured limit".to_string()
                },
                None,
            ),
            ApiError::UnsupportedMediaType(m) => (
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "Unsupported media type",
                m,
                None,
            ),
            ApiError::BadRequest(m) => (StatusCode::BAD_REQUEST, "Bad request", m, None),
            ApiError::InvalidRequest(r) => {
                let errors: Vec<_> = r
                    .problems
                    .iter()
                    .map(|p| super::schema::ProblemField {
                        detail: p.message.clone(),
                        pointer: p.pointer.clone(),
                        reason: p.kind.as_str(),
                    })
                    .collect();
                let detail: Vec<String> = r.problems.iter().map(ToString::to_string).collect();
                (
                    StatusCode::UNPROCESSABLE_ENTITY,
                    "Invalid request",
                    detail.join("; "),
                    Some(errors),
                )
            }
            ApiError::Invalid(r) => {
                let errors: Vec<_> = r
                    .problems
                    .iter()
                    .map(|p| super::schema::ProblemField {
                        detail: p.message.clone(),
                        pointer: p.pointer.clone(),
                        reason: p.kind.as_str(),
                    })
                    .collect();
                (
                    StatusCode::UNPROCESSABLE_ENTITY,
                    "Invalid report",
                    r.to_string(),
                    Some(errors),
                )
            }
            ApiError::Timeout(limit) => (
                StatusCode::REQUEST_TIMEOUT,
                "Request timeout",
                format!(
                    "the request was not completed within {} s (a slow body, or a slow dependency); nothing of it was stored unless a retry says duplicate",
                    limit.as_secs()
                ),
                None,
            ),
            ApiError::TooManyRequests(secs) => (
                StatusCode::TOO_MANY_REQUESTS,
                "Too many requests",
                format!("this client's request rate is over its limit: retry in {secs} s"),
                None,
            ),
            ApiError::Unavailable(cause) => {
                tracing::warn!(%cause, "dependency unavailable");
                (
                    StatusCode::SERVICE_UNAVAILABLE,
                    "Service unavailable",
                    "a dependency is unavailable; retry later".to_string(),
                    None,
                )
            }
            ApiError::Internal(cause) => {
                tracing::error!(%cause, "internal error");
                (
                    StatusCode::INTERNAL_SERVER_ERROR,
                    "Internal error",
                    "the request failed; it was logged".to_string(),
                    None,
                )
            }
        };
        let body = super::schema::Problem {
            detail,
            errors,
            status: status.as_u16(),
            title,
            kind: "about:blank",
        };
        let body = serde_json::to_string(&body).expect("a problem serialises");
        let mut resp = (status, body).into_response();
        resp.headers_mut().insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/problem+json"),
        );
        if status == StatusCode::SERVICE_UNAVAILABLE {
            resp.headers_mut()
                .insert(header::RETRY_AFTER, HeaderValue::from_static("5"));
        }
        if status == StatusCode::UNAUTHORIZED {
            resp.headers_mut()
                .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        resp
    }
}
