//! Bearer API keys with roles. Keys are checked against their stored SHA-256; the key itself is
//! never logged or stored. Each way of failing has its own code: `missing_authorization`,
//! `malformed_authorization`, `unknown_key`, `key_revoked`, `key_expired`. The scheme is case-insensitive (RFC 7235).

use axum::extract::FromRequestParts;
use axum::http::header::AUTHORIZATION;
use axum::http::request::Parts;

use super::{ApiError, AppState};
use crate::service::Caller;

/// The token of an `Authorization` header value: `Bearer <token>`, the scheme in any case.
pub fn bearer_token(value: &[u8]) -> Result<&str, ApiError> {
    let text = std::str::from_utf8(value).map_err(|_| ApiError::MalformedAuthorization)?;
    let (scheme, token) = text.trim().split_once(' ').ok_or(ApiError::MalformedAuthorization)?;
    let token = token.trim();
    if !scheme.eq_ignore_ascii_case("bearer") || token.is_empty() || token.contains(char::is_whitespace) {
        return Err(ApiError::MalformedAuthorization);
    }
    Ok(token)
}

/// The caller a key stands for ([`crate::service::Service::authenticate`]), within its rate
/// limit when one is set.
pub async fn caller_of_token(state: &AppState, token: &str) -> Result<Caller, ApiError> {
    let caller = state.service.authenticate(token, time::OffsetDateTime::now_utc()).await?;
    // Only an authenticated key spends its own budget: a stranger cannot use up another's.
    if let Some(limiter) = &state.limiter
        && let Err(not_until) = limiter.check_key(&caller.key_id)
    {
        let wait = not_until.wait_time_from(governor::clock::Clock::now(&governor::clock::DefaultClock::default()));
        return Err(ApiError::RateLimited { retry_after_s: wait.as_secs() + 1 });
    }
    Ok(caller)
}

impl FromRequestParts<AppState> for Caller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, Self::Rejection> {
        let header = parts.headers.get(AUTHORIZATION).ok_or(ApiError::MissingAuthorization)?;
        let token = bearer_token(header.as_bytes())?;
        caller_of_token(state, token).await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_bearer_scheme_is_case_insensitive_and_anything_else_is_malformed() {
        for ok in ["Bearer k", "bearer k", "BEARER k", "bEaReR  k "] {
            assert_eq!(bearer_token(ok.as_bytes()).unwrap(), "k", "{ok}");
        }
        for bad in ["Bearer", "Bearer ", "Basic k", "k", "Bearer a b", "Token k"] {
            assert!(matches!(bearer_token(bad.as_bytes()), Err(ApiError::MalformedAuthorization)), "{bad}");
        }
        assert!(matches!(bearer_token(&[0x42, 0xff, 0x20, 0x6b]), Err(ApiError::MalformedAuthorization)));
    }
}
