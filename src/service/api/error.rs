//! The API's errors: every one an OGC exception (`type`, `title`, `status`, `detail`), a
//! validation failure with every problem and its JSON pointer; and the body extractor that
//! turns an oversized or unreadable body into one.

use super::*;

/// An OGC exception response.
#[derive(Debug)]
pub struct ApiError {
    pub(super) status: StatusCode,
    pub(super) kind: String,
    pub(super) title: String,
    pub(super) detail: String,
    pub(super) problems: Vec<Value>,
    /// Seconds after which a client may try again (`Retry-After`).
    pub(super) retry_after_s: Option<u64>,
}

impl ApiError {
    pub(super) fn new(
        status: StatusCode,
        kind: &str,
        title: &str,
        detail: impl Into<String>,
    ) -> Self {
        ApiError {
            status,
            kind: if kind.contains(':') {
                kind.to_string()
            } else {
                format!("{EXC}{kind}")
            },
            title: title.into(),
            detail: detail.into(),
            problems: Vec::new(),
            retry_after_s: None,
        }
    }

    /// This error with a `Retry-After` of `s` seconds.
    pub(super) fn retry_after(mut self, s: u64) -> Self {
        self.retry_after_s = Some(s);
        self
    }

    pub(super) fn bad(detail: impl Into<String>) -> Self {
        Self::new(
            StatusCode::BAD_REQUEST,
            "urn:levee:error:invalid-request",
            "Invalid request",
            detail,
        )
    }

    pub(super) fn no_job(id: &str) -> Self {
        Self::new(
            StatusCode::NOT_FOUND,
            "no-such-job",
            "No such job",
            format!("there is no job {id:?}"),
        )
    }

    /// A server error: the cause (with its causes) goes to the log, not to the client.
    pub(super) fn internal(e: &dyn std::error::Error) -> Self {
        Self::internal_msg(crate::tools::error::report(e))
    }

    /// A server error described by `what`, which goes to the log only.
    pub(super) fn internal_msg(what: impl std::fmt::Display) -> Self {
        let token = Uuid::now_v7();
        eprintln!("levee: error {token}: {what}");
        Self::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "urn:levee:error:internal",
            "Internal server error",
            format!("the server could not answer; the log names this error {token}"),
        )
    }
}

/// Errors that reach a route are server errors ([`ApiError::internal`]).
macro_rules! internal_from {
    ($($t:ty),* $(,)?) => {$(
        impl From<$t> for ApiError {
            fn from(e: $t) -> Self {
                ApiError::internal(&e)
            }
        }
    )*};
}

internal_from!(
    crate::tools::error::ToolError,
    crate::service::store::StoreError,
    crate::service::artifacts::ArtifactsError,
    crate::run::probes::ProbeTableError,
    std::io::Error,
    serde_json::Error,
);

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut body = json!({
            "type": self.kind,
            "title": self.title,
            "status": self.status.as_u16(),
            "detail": self.detail,
        });
        if !self.problems.is_empty() {
            body["problems"] = Value::Array(self.problems);
        }
        let mut r = (self.status, Json(body)).into_response();
        r.headers_mut().insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/problem+json"),
        );
        if let Some(s) = self.retry_after_s
            && let Ok(v) = HeaderValue::from_str(&s.to_string())
        {
            r.headers_mut().insert(header::RETRY_AFTER, v);
        }
        if self.status == StatusCode::PAYLOAD_TOO_LARGE {
            // The body was left unread, so the connection cannot carry another request: say
            // so, or a client's pool reuses it and its next request dies with the socket.
            r.headers_mut()
                .insert(header::CONNECTION, HeaderValue::from_static("close"));
        }
        r
    }
}

pub(super) type ApiResult<T> = Result<T, ApiError>;

/// The request body as bytes, with the body limit answered as an OGC 413.
pub struct Body_(pub Bytes);

impl<S: Send + Sync> FromRequest<S> for Body_ {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        match Bytes::from_request(req, state).await {
            Ok(b) => Ok(Body_(b)),
            Err(e) if e.status() == StatusCode::PAYLOAD_TOO_LARGE => Err(ApiError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                "urn:levee:error:payload-too-large",
                "Request body too large",
                "the request body is larger than the server's limit (see `levee serve --body-limit-mb`)",
            )),
            Err(e) => Err(ApiError::bad(format!("unreadable request body: {e}"))),
        }
    }
}

pub(super) fn invalid(problems: Vec<Value>) -> ApiError {
    let n = problems.len();
    let mut e = ApiError::new(
        StatusCode::BAD_REQUEST,
        "urn:levee:error:invalid-inputs",
        "Invalid inputs",
        format!(
            "{n} problem(s) in the request; nothing was queued: {}",
            problems
                .iter()
                .map(|p| format!(
                    "{}: {}",
                    p["pointer"].as_str().unwrap_or(""),
                    p["reason"].as_str().unwrap_or("")
                ))
                .collect::<Vec<_>>()
                .join("; ")
        ),
    );
    e.problems = problems;
    e
}
