//! API keys: who is calling, and whether they may.
//!
//! A job belongs to the key that submitted it. Only that key, or an admin key
//! (`levee apikey create --admin`), may dismiss it. Where keys are required (a non-loopback
//! address, or `--require-api-keys`), reading a job (its status, results, files and streams)
//! and the job list needs a key too, and a key sees its own jobs only, unless the server
//! runs with `--public-read`. On an open loopback server a job submitted without a key may
//! be read and dismissed by anyone.
//!
//! Keys are 256-bit random strings; the store keeps their SHA-256 hash, unsalted: with keys
//! that random a salt or a slow hash adds nothing (no dictionary to guess from).

use super::*;
use crate::service::store::ApiKey;

/// The key given with a request: `Authorization: Bearer KEY` (the scheme in any case),
/// `X-Api-Key: KEY` or `?api_key=KEY`.
fn given_key<'a>(headers: &'a HeaderMap, query_key: Option<&'a str>) -> Option<&'a str> {
    headers
        .get(header::AUTHORIZATION)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| {
            let (scheme, key) = v.trim().split_once(' ')?;
            scheme.eq_ignore_ascii_case("bearer").then(|| key.trim())
        })
        .or_else(|| headers.get("x-api-key").and_then(|v| v.to_str().ok()))
        .or(query_key)
}

/// The API key of a request, checked against the store: None when none was given.
pub(super) async fn caller_key(
    svc: &Service,
    headers: &HeaderMap,
    query_key: Option<&str>,
) -> ApiResult<Option<ApiKey>> {
    match given_key(headers, query_key) {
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

/// Whether reads are limited to each key's own jobs.
pub(super) fn reads_by_owner(svc: &Service) -> bool {
    svc.cfg.keys_required() && !svc.cfg.public_read
}

/// Whether `key` may read job `j`.
pub(super) fn may_read(svc: &Service, key: Option<&ApiKey>, j: &Job) -> bool {
    if !reads_by_owner(svc) {
        return true;
    }
    key.is_some_and(|k| k.admin || j.api_key_id.as_deref() == Some(k.id.as_str()))
}

/// Whether `key` may dismiss job `j`.
pub(super) fn may_dismiss(svc: &Service, key: Option<&ApiKey>, j: &Job) -> bool {
    match (key, j.api_key_id.as_deref()) {
        (Some(k), _) if k.admin => true,
        (Some(k), Some(owner)) => k.id == owner,
        (None, Some(_)) => false,
        // a job submitted without a key: anyone's on an open server, an admin's otherwise
        (_, None) => !svc.cfg.keys_required(),
    }
}

/// The job `id` if the caller may read it; a job of another key is answered as no job.
pub(super) async fn readable(
    svc: &Service,
    headers: &HeaderMap,
    query_key: Option<&str>,
    id: &str,
) -> ApiResult<Job> {
    let key = if reads_by_owner(svc) {
        caller_key(svc, headers, query_key).await?
    } else {
        None
    };
    let j = super::jobs::load(svc, id).await?;
    if may_read(svc, key.as_ref(), &j) {
        Ok(j)
    } else {
        Err(ApiError::no_job(id))
    }
}

#[derive(serde::Deserialize)]
pub(super) struct KeyQuery {
    pub(super) api_key: Option<String>,
}
