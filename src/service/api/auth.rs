//! API keys: who is calling, and whether they may.

use super::*;

/// The API key of a request, checked against the store: None when none was given.
pub(super) async fn caller_key(
    svc: &Service,
    headers: &HeaderMap,
    query_key: Option<&str>,
) -> ApiResult<Option<crate::service::store::ApiKey>> {
    let given = headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.strip_prefix("Bearer "))
        .or_else(|| headers.get("x-api-key").and_then(|v| v.to_str().ok()))
        .or(query_key);
    match given {
        None if svc.cfg.keys_required() => Err(ApiError::new(
            StatusCode::UNAUTHORIZED,
            "urn:levee:error:unauthorized",
            "API key required",
            "this server needs an API key for this request: send `Authorization: Bearer KEY` (keys are made with `levee apikey create`)",
        )),
        None => Ok(None),
        Some(k) => match svc.store.api_key(&key_hash(k.trim())).await? {
            Some(key) => Ok(Some(key)),
            None => Err(ApiError::new(
                StatusCode::UNAUTHORIZED,
                "urn:levee:error:unauthorized",
                "Unknown API key",
                "the API key is not known to this server",
            )),
        },
    }
}

#[derive(serde::Deserialize)]
pub(super) struct KeyQuery {
    pub(super) api_key: Option<String>,
}
