//! Who calls: a bearer key checked against its stored hash, its revocation and expiry; the
//! first start's keys; the key commands' use cases. Keys read from the store are trusted for
//! [`KEY_CACHE_TTL`] (by the `now` each call passes), so that a revocation made on another
//! replica, or by `keys revoke`, reaches this one within a second.

use std::collections::HashMap;

use time::OffsetDateTime;

use super::admin::new_key;
use super::{Caller, Service, ServiceError, rfc3339};
use crate::keys::{self, KeyRefusal, Role, StoredKey};
use crate::store::KeyStore;

/// Longest a key read from the store is trusted before it is read again.
pub const KEY_CACHE_TTL: time::Duration = time::Duration::seconds(1);

/// Keys read from the store, each with when (by the callers' clock) it was read.
#[derive(Debug, Default)]
pub(crate) struct KeyCache(std::sync::RwLock<HashMap<String, (StoredKey, OffsetDateTime)>>);

impl KeyCache {
    fn fresh(&self, id: &str, now: OffsetDateTime) -> Option<StoredKey> {
        let map = self.0.read().unwrap_or_else(|p| p.into_inner());
        map.get(id).filter(|(_, read)| now - *read < KEY_CACHE_TTL && now >= *read).map(|(k, _)| k.clone())
    }

    fn put(&self, key: StoredKey, now: OffsetDateTime) {
        self.0.write().unwrap_or_else(|p| p.into_inner()).insert(key.id.clone(), (key, now));
    }

    fn forget(&self, id: &str) {
        self.0.write().unwrap_or_else(|p| p.into_inner()).remove(id);
    }
}

/// Why a bearer key is refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeyProblem {
    /// Not a key of this service (unknown id, or the wrong secret).
    Unknown,
    /// Revoked or expired (only said to the holder of the secret).
    Withdrawn(KeyRefusal),
}

impl Service {
    /// The caller a bearer key stands for: its hash checked against the stored one, then its
    /// revocation and expiry at `now`. A wrong secret is [`KeyProblem::Unknown`] whatever the
    /// key's state.
    pub async fn authenticate(&self, token: &str, now: OffsetDateTime) -> Result<Caller, ServiceError> {
        let unknown = || ServiceError::Key(KeyProblem::Unknown);
        let id = keys::key_id(token).ok_or_else(unknown)?;
        let stored = match self.0.keys.fresh(id, now) {
            Some(k) => k,
            // Not seen yet (made by `keys create` while the service runs), or read over a
            // second ago (it may have been revoked since): read it again.
            None => {
                let Some(k) = self.store().key(id).await? else {
                    self.0.keys.forget(id);
                    return Err(unknown());
                };
                self.0.keys.put(k.clone(), now);
                k
            }
        };
        if !keys::matches(token, &stored) {
            return Err(unknown());
        }
        stored.usable(now).map_err(|why| ServiceError::Key(KeyProblem::Withdrawn(why)))?;
        Ok(Caller { key_id: stored.id, role: stored.role, user: stored.user })
    }

    /// Creates one key per role when the store has none; returns `(role, key)` to show once.
    pub async fn bootstrap_keys(&self, now: OffsetDateTime) -> Result<Vec<(Role, String)>, ServiceError> {
        if !self.store().keys().await?.is_empty() {
            return Ok(Vec::new());
        }
        let mut shown = Vec::new();
        let mut stored = Vec::new();
        for role in Role::ALL {
            let (token, key) = new_key(role, None)?;
            shown.push((role, token));
            stored.push(key);
        }
        self.store().add_keys(&stored, &rfc3339(now)).await?;
        Ok(shown)
    }
}
