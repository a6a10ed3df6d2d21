//! API keys: generation, parsing and hashing. Only a key's SHA-256 is ever stored.
//!
//! A key reads `gcds_<id>_<secret>`: a 16-hex-digit public id (what logs and audit records
//! name) and 48 hex digits (192 bits) of secret from the operating system's generator.

use rand::TryRngCore;
use rand::rngs::OsRng;
use serde::Serialize;

use crate::digest::{hex, sha256};

/// What a key may do.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// EHR integrations: post windows.
    Integration,
    /// Clinicians: read advice, give feedback.
    Clinician,
    /// Auditors: read history, verify the chain.
    Auditor,
}

impl Role {
    /// All roles.
    pub const ALL: [Role; 3] = [Role::Integration, Role::Clinician, Role::Auditor];

    /// Name as stored.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Integration => "integration",
            Role::Clinician => "clinician",
            Role::Auditor => "auditor",
        }
    }

    /// Parses a stored name.
    pub fn parse(s: &str) -> Option<Role> {
        Role::ALL.into_iter().find(|r| r.as_str() == s)
    }
}

impl TryFrom<String> for Role {
    type Error = String;

    fn try_from(s: String) -> Result<Self, Self::Error> {
        s.parse()
    }
}

impl std::str::FromStr for Role {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Role::parse(s).ok_or_else(|| format!("unknown role {s:?}; the roles are integration, clinician and auditor"))
    }
}

/// A key as stored: id, role and the SHA-256 of the whole key (a row of `api_keys`).
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct StoredKey {
    /// Public id.
    pub id: String,
    /// Role.
    #[sqlx(try_from = "String")]
    pub role: Role,
    /// `sha256:` + hex of the key.
    pub secret_sha256: String,
    /// The person the key belongs to (`keys create --user`); `None` for a shared role key.
    #[sqlx(rename = "user_label")]
    pub user: Option<String>,
    /// When it was made (RFC 3339, UTC); empty until stored.
    pub created_at: String,
    /// When it stops working (RFC 3339, UTC), if ever.
    pub expires_at: Option<String>,
    /// When it was revoked (RFC 3339, UTC), if it was.
    pub revoked_at: Option<String>,
}

/// Why a stored key that matches is refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeyRefusal {
    /// `keys revoke` was run on it.
    Revoked,
    /// Its expiry has passed.
    Expired,
}

impl StoredKey {
    /// Whether the key may be used at `now`.
    pub fn usable(&self, now: time::OffsetDateTime) -> Result<(), KeyRefusal> {
        let parse = |s: &str| time::OffsetDateTime::parse(s, &time::format_description::well_known::Rfc3339).ok();
        if self.revoked_at.is_some() {
            return Err(KeyRefusal::Revoked);
        }
        // An expiry that does not read back is taken as passed: refuse rather than guess.
        match self.expires_at.as_deref().map(parse) {
            Some(Some(t)) if now < t => Ok(()),
            Some(_) => Err(KeyRefusal::Expired),
            None => Ok(()),
        }
    }
}

/// Parses a lifetime such as `90d`, `12h` or `30m`.
pub fn lifetime(text: &str) -> Result<time::Duration, String> {
    let t = text.trim();
    let (n, unit) = t.split_at(t.len().saturating_sub(1));
    let n: i64 = n.parse().map_err(|_| format!("{text:?} is not a lifetime such as 90d, 12h or 30m"))?;
    if n <= 0 || n > 3650 * 24 * 60 {
        return Err(format!("{text:?}: a lifetime is positive and at most 10 years"));
    }
    match unit {
        "d" => Ok(time::Duration::days(n)),
        "h" => Ok(time::Duration::hours(n)),
        "m" => Ok(time::Duration::minutes(n)),
        _ => Err(format!("{text:?} is not a lifetime such as 90d, 12h or 30m")),
    }
}

/// Longest user label.
pub const MAX_USER_LABEL_CHARS: usize = 100;

/// Checks a user label: 1-100 printable characters after trimming.
pub fn user_label(label: &str) -> Result<String, String> {
    let t = label.trim();
    if t.is_empty() || t.chars().count() > MAX_USER_LABEL_CHARS || t.chars().any(char::is_control) {
        return Err(format!("a user label is 1-{MAX_USER_LABEL_CHARS} printable characters, such as \"RN J. Smith\""));
    }
    Ok(t.to_string())
}

/// A new key for `role`, labelled with `user`: the text to hand over once, and what is stored.
pub fn generate(role: Role, user: Option<String>) -> Result<(String, StoredKey), rand::rand_core::OsError> {
    let mut id = [0u8; 8];
    let mut secret = [0u8; 24];
    OsRng.try_fill_bytes(&mut id)?;
    OsRng.try_fill_bytes(&mut secret)?;
    let id = hex(&id);
    let token = format!("gcds_{id}_{}", hex(&secret));
    let stored = StoredKey {
        id,
        role,
        secret_sha256: sha256(token.as_bytes()),
        user,
        created_at: String::new(),
        expires_at: None,
        revoked_at: None,
    };
    Ok((token, stored))
}

/// `n` bytes from the operating system's generator, base64url without padding: session ids
/// and one-time form tokens.
pub fn random_token(n: usize) -> Result<String, rand::rand_core::OsError> {
    use base64::Engine as _;
    let mut bytes = vec![0u8; n];
    OsRng.try_fill_bytes(&mut bytes)?;
    Ok(base64::engine::general_purpose::URL_SAFE_NO_PAD.encode(bytes))
}

/// The public id of a key, if it has the key's shape.
pub fn key_id(token: &str) -> Option<&str> {
    let rest = token.strip_prefix("gcds_")?;
    let (id, secret) = rest.split_once('_')?;
    let hexish = |s: &str, n: usize| s.len() == n && s.bytes().all(|b| b.is_ascii_hexdigit());
    (hexish(id, 16) && hexish(secret, 48)).then_some(id)
}

/// True when `token` is the key stored as `key`; compares hashes in constant time.
pub fn matches(token: &str, key: &StoredKey) -> bool {
    same_secret(&sha256(token.as_bytes()), &key.secret_sha256)
}

/// True when two secrets (hashes, tokens) are equal, compared in time that does not depend on
/// where they differ.
pub fn same_secret(a: &str, b: &str) -> bool {
    a.len() == b.len() && a.bytes().zip(b.bytes()).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_generated_key_parses_and_matches_only_itself() {
        let (token, stored) = generate(Role::Clinician, None).unwrap();
        assert_eq!(key_id(&token), Some(stored.id.as_str()));
        assert!(matches(&token, &stored));
        let (other, _) = generate(Role::Clinician, None).unwrap();
        assert!(!matches(&other, &stored));
        assert!(!stored.secret_sha256.contains(&token[22..]), "the secret is not stored");
    }

    #[test]
    fn a_revoked_or_expired_key_is_refused_with_its_reason() {
        let (_, mut k) = generate(Role::Clinician, None).unwrap();
        let now = time::macros::datetime!(2026-12-12 08:00 UTC);
        assert_eq!(k.usable(now), Ok(()));
        k.expires_at = Some("2026-12-12T08:00:01Z".into());
        assert_eq!(k.usable(now), Ok(()));
        k.expires_at = Some("2026-12-12T08:00:00Z".into());
        assert_eq!(k.usable(now), Err(KeyRefusal::Expired));
        k.expires_at = Some("soon".into());
        assert_eq!(k.usable(now), Err(KeyRefusal::Expired), "an unreadable expiry refuses");
        k.expires_at = None;
        k.revoked_at = Some("2026-12-01T00:00:00Z".into());
        assert_eq!(k.usable(now), Err(KeyRefusal::Revoked));
        assert_eq!(lifetime("90d"), Ok(time::Duration::days(90)));
        assert_eq!(lifetime("12h"), Ok(time::Duration::hours(12)));
        for bad in ["", "d", "0d", "-1d", "5y", "1.5d"] {
            assert!(lifetime(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn malformed_keys_have_no_id() {
        for bad in [
            "",
            "gcds_",
            "gcds_0123456789abcdef",
            "abc_0123456789abcdef_00",
            "gcds_0123456789abcdeg_000000000000000000000000000000000000000000000000",
        ] {
            assert_eq!(key_id(bad), None, "{bad}");
        }
    }
}
