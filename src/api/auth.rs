//! Bearer API keys with roles. Keys are checked against their stored SHA-256; the key itself is
//! never logged or stored.

use axum::extract::FromRequestParts;
use axum::http::header::AUTHORIZATION;
use axum::http::request::Parts;

use super::{ApiError, AppState};
use crate::store::keys::{self, Role};

/// The authenticated caller.
#[derive(Debug, Clone)]
pub struct Caller {
    /// The key's public id.
    pub key_id: String,
    /// Its role.
    pub role: Role,
}

impl Caller {
    /// Refuses (403) unless the caller has one of `roles`.
    pub fn require(&self, roles: &[Role], action: &'static str) -> Result<(), ApiError> {
        if roles.contains(&self.role) { Ok(()) } else { Err(ApiError::Forbidden { role: self.role.as_str(), action }) }
    }
}

impl FromRequestParts<AppState> for Caller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, Self::Rejection> {
        let token = parts
            .headers
            .get(AUTHORIZATION)
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.strip_prefix("Bearer "))
            .map(str::trim)
            .ok_or(ApiError::Unauthorized)?;
        let id = keys::key_id(token).ok_or(ApiError::Unauthorized)?;
        let known =
            state.keys.read().map_err(|_| ApiError::Internal("key table lock poisoned".into()))?.get(id).cloned();
        let stored = match known {
            Some(k) => k,
            // A key made by `glycemic-cds keys create` while the service runs: look it up once.
            None => {
                let k = state.store.key(id).await?.ok_or(ApiError::Unauthorized)?;
                state
                    .keys
                    .write()
                    .map_err(|_| ApiError::Internal("key table lock poisoned".into()))?
                    .insert(k.id.clone(), k.clone());
                k
            }
        };
        if !keys::matches(token, &stored) {
            return Err(ApiError::Unauthorized);
        }
        Ok(Caller { key_id: stored.id, role: stored.role })
    }
}
