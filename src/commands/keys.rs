//! `glycemic-cds keys`: create a key for a role (shown once, only its hash stored) or list the
//! keys' ids and roles. Works beside a running service: it picks up a new key on first use.

use anyhow::Context;

use crate::keys::{self, Role};
use crate::service::{Admin, ServiceError};

async fn open(database: &str) -> anyhow::Result<Admin> {
    Admin::open(database).await.context("opening the audit database")
}

/// Creates a key for `role`, labelled with the person it belongs to, valid for `lifetime` if
/// given; returns `(key id, key)`.
pub async fn create(
    database: &str,
    role: Role,
    user: Option<String>,
    lifetime: Option<&str>,
) -> anyhow::Result<(String, String)> {
    let user = user.map(|u| keys::user_label(&u)).transpose().map_err(|e| anyhow::anyhow!(e))?;
    let lifetime = lifetime.map(keys::lifetime).transpose().map_err(|e| anyhow::anyhow!(e))?;
    let admin = open(database).await?;
    let made = admin.create_key(role, user, lifetime, time::OffsetDateTime::now_utc()).await;
    admin.close().await;
    Ok(made?)
}

/// Every key as stored (never the key itself), ordered by role and id.
pub async fn list(database: &str) -> anyhow::Result<Vec<keys::StoredKey>> {
    let admin = open(database).await?;
    let keys = admin.keys().await;
    admin.close().await;
    Ok(keys?)
}

/// The listing: a header, then one tab-separated line per key.
pub fn listing(keys: &[keys::StoredKey]) -> String {
    let mut out = String::from("id\trole\tuser\tcreated\texpires\trevoked\n");
    for k in keys {
        let or_dash = |v: Option<&str>| v.unwrap_or("-").to_string();
        out += &format!(
            "{}\t{}\t{}\t{}\t{}\t{}\n",
            k.id,
            k.role.as_str(),
            or_dash(k.user.as_deref()),
            k.created_at,
            or_dash(k.expires_at.as_deref()),
            or_dash(k.revoked_at.as_deref())
        );
    }
    out
}

/// Revokes a key by id: every replica refuses it within a second, and its page sessions end.
pub async fn revoke(database: &str, id: &str) -> anyhow::Result<()> {
    let admin = open(database).await?;
    let done = admin.revoke_key(id, time::OffsetDateTime::now_utc()).await;
    admin.close().await;
    match done {
        Err(ServiceError::NotFound(_)) => anyhow::bail!("no key has the id {id:?} (`keys list` shows the ids)"),
        Err(e) => Err(e.into()),
        Ok(false) => anyhow::bail!("key {id} was already revoked"),
        Ok(true) => Ok(()),
    }
}
