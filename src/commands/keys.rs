//! `glycemic-cds keys`: create a key for a role (shown once, only its hash stored) or list the
//! keys' ids and roles. Works beside a running service: it picks up a new key on first use.

use anyhow::Context;

use crate::keys::{self, Role};
use crate::store;
use crate::store::KeyStore;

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
    let (store, writer) = store::open(database).await.context("opening the audit database")?;
    let (token, mut stored) =
        keys::generate(role, user).map_err(|e| anyhow::anyhow!("the system's random generator failed: {e}"))?;
    let now = time::OffsetDateTime::now_utc();
    stored.expires_at = lifetime.map(|l| crate::units::rfc3339(now + l));
    store.add_keys(std::slice::from_ref(&stored), &crate::units::rfc3339(now)).await?;
    drop(store);
    writer.await.ok();
    Ok((stored.id, token))
}

/// Every key as stored (never the key itself), ordered by role and id.
pub async fn list(database: &str) -> anyhow::Result<Vec<keys::StoredKey>> {
    let (store, writer) = store::open(database).await.context("opening the audit database")?;
    let mut out = store.keys().await?;
    out.sort_by(|a, b| (a.role, &a.id).cmp(&(b.role, &b.id)));
    drop(store);
    writer.await.ok();
    Ok(out)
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
    let (store, writer) = store::open(database).await.context("opening the audit database")?;
    let known = store.key(id).await?;
    let now = crate::units::rfc3339(time::OffsetDateTime::now_utc());
    let done = store.revoke_key(id, &now).await?;
    drop(store);
    writer.await.ok();
    match (known, done) {
        (None, _) => anyhow::bail!("no key has the id {id:?} (`keys list` shows the ids)"),
        (Some(_), false) => anyhow::bail!("key {id} was already revoked"),
        (Some(_), true) => Ok(()),
    }
}
