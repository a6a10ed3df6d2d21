//! Who may call the CDS services (`spec/interop.md`, "Security of the CDS endpoints"): every
//! call carries a JWT from a configured CDS client, checked with `jsonwebtoken` against the
//! client's keys. Each failed check has its own reason code; the token itself never appears in
//! an error or a log line.

use std::path::Path;

use base64::Engine as _;
use jsonwebtoken::jwk::{Jwk, JwkSet};
use jsonwebtoken::{Algorithm, DecodingKey, Validation};
use serde::Deserialize;

/// The signature algorithms accepted; never `none` or an HMAC.
pub const ALGORITHMS: [&str; 4] = ["ES384", "RS384", "ES256", "RS256"];
/// Largest age of `iat` (s), and the clock leeway (s).
pub const MAX_IAT_AGE_S: i64 = 300;
/// Clock leeway for `exp` and `iat` (s).
pub const LEEWAY_S: i64 = 60;

/// One CDS client: an EHR.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Client {
    /// The `iss` its tokens carry.
    pub iss: String,
    /// Its public keys, inline (or fetched from `jwks_url` at start).
    #[serde(default = "empty_key_set")]
    pub jwks: JwkSet,
    /// Where its key set is published (https), instead of `jwks`; fetched once at start.
    #[serde(default)]
    pub jwks_url: Option<String>,
    /// FHIR servers the service may fetch from for this client.
    #[serde(default)]
    pub fhir_servers: Vec<String>,
    /// Browser origins allowed by CORS.
    #[serde(default)]
    pub origins: Vec<String>,
}

fn empty_key_set() -> JwkSet {
    JwkSet { keys: Vec::new() }
}

/// Every key has a kid and is a usable public key.
fn check_keys(iss: &str, set: &JwkSet, path: &str) -> Result<(), ClientFileError> {
    for k in &set.keys {
        if k.common.key_id.is_none() {
            return Err(ClientFileError { path: path.into(), message: format!("{iss}: every key needs a kid") });
        }
        DecodingKey::from_jwk(k).map_err(|e| ClientFileError { path: path.into(), message: format!("{iss}: {e}") })?;
    }
    Ok(())
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
struct ClientFile {
    clients: Vec<Client>,
}

/// Why a client file was refused.
#[derive(Debug, thiserror::Error)]
#[error("CDS client file {path}: {message}")]
pub struct ClientFileError {
    /// The file.
    pub path: String,
    /// What is wrong.
    pub message: String,
}

/// The configured clients.
#[derive(Debug, Default)]
pub struct Clients {
    clients: Vec<Client>,
}

/// Why a call was refused: each a distinct reason code of the 401.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum TokenRejection {
    /// No `Authorization: Bearer`.
    #[error("no Authorization: Bearer <JWT> header")]
    Missing,
    /// Not three base64url parts with JSON header and claims.
    #[error("the bearer token is not a well-formed JWT")]
    Malformed,
    /// `alg` is `none`, an HMAC, or not on the allow-list.
    #[error("the JWT's alg is not one of ES384, RS384, ES256, RS256")]
    AlgorithmNotAllowed,
    /// `typ` present and not `JWT`.
    #[error("the JWT's typ must be JWT")]
    WrongType,
    /// `iss` is not a configured client.
    #[error("the JWT's iss is not a configured CDS client")]
    UnknownIssuer,
    /// `kid` missing or not in the client's key set.
    #[error("the JWT's kid is not one of the client's keys")]
    UnknownKey,
    /// The signature does not verify.
    #[error("the JWT's signature does not verify with the client's key")]
    BadSignature,
    /// `aud` does not contain the URL called.
    #[error("the JWT's aud is not the URL called")]
    WrongAudience,
    /// `exp` is past.
    #[error("the JWT has expired")]
    Expired,
    /// `iat` is more than 5 minutes old (or in the future).
    #[error("the JWT's iat is more than 5 minutes old or in the future")]
    IssuedTooLongAgo,
    /// A required claim (`iss`, `aud`, `exp`, `iat`, `jti`) is missing.
    #[error("the JWT lacks a required claim (iss, aud, exp, iat, jti)")]
    MissingClaim,
    /// The `jti` was seen before.
    #[error("the JWT's jti was already used")]
    Replayed,
}

impl TokenRejection {
    /// The stable reason code.
    pub fn code(self) -> &'static str {
        match self {
            TokenRejection::Missing => "jwt_missing",
            TokenRejection::Malformed => "jwt_malformed",
            TokenRejection::AlgorithmNotAllowed => "jwt_algorithm_not_allowed",
            TokenRejection::WrongType => "jwt_wrong_type",
            TokenRejection::UnknownIssuer => "jwt_unknown_issuer",
            TokenRejection::UnknownKey => "jwt_unknown_key",
            TokenRejection::BadSignature => "jwt_bad_signature",
            TokenRejection::WrongAudience => "jwt_wrong_audience",
            TokenRejection::Expired => "jwt_expired",
            TokenRejection::IssuedTooLongAgo => "jwt_iat_too_old",
            TokenRejection::MissingClaim => "jwt_missing_claim",
            TokenRejection::Replayed => "jwt_replayed",
        }
    }
}

/// The verified claims the service uses.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Verified {
    /// The client's `iss`.
    pub iss: String,
    /// The token's `jti`.
    pub jti: String,
    /// Until when (Unix s) this token could be accepted: its `jti` must stay claimed that long.
    pub acceptable_until: i64,
}

impl Verified {
    /// The id under which the token's one use is claimed: the SHA-256 of its issuer and `jti`
    /// (the store never sees either).
    pub fn replay_id(&self) -> String {
        crate::digest::sha256(format!("cds jti\n{}\n{}", self.iss, self.jti).as_bytes())
    }
}

#[derive(Deserialize)]
struct RawHeader {
    alg: Option<String>,
    typ: Option<String>,
    kid: Option<String>,
}

#[derive(Deserialize)]
struct PeekClaims {
    iss: Option<String>,
}

#[derive(Deserialize)]
struct Claims {
    iss: String,
    iat: i64,
    exp: i64,
    jti: String,
}

fn b64_json<T: serde::de::DeserializeOwned>(part: &str) -> Result<T, TokenRejection> {
    let bytes = base64::engine::general_purpose::URL_SAFE_NO_PAD
        .decode(part.trim_end_matches('='))
        .map_err(|_| TokenRejection::Malformed)?;
    serde_json::from_slice(&bytes).map_err(|_| TokenRejection::Malformed)
}

impl Clients {
    /// Reads the client file: `{"clients": [{"iss", "jwks": {"keys": [...]}, "fhir_servers",
    /// "origins"}]}`.
    pub fn from_json(text: &str, path: &str) -> Result<Self, ClientFileError> {
        super::crypto::install();
        let file: ClientFile =
            serde_json::from_str(text).map_err(|e| ClientFileError { path: path.into(), message: e.to_string() })?;
        for c in &file.clients {
            match (&c.jwks_url, c.jwks.keys.is_empty()) {
                (None, true) => {
                    return Err(ClientFileError {
                        path: path.into(),
                        message: format!("{}: give its keys as jwks or jwks_url", c.iss),
                    });
                }
                (Some(_), false) => {
                    return Err(ClientFileError {
                        path: path.into(),
                        message: format!("{}: give jwks or jwks_url, not both", c.iss),
                    });
                }
                _ => check_keys(&c.iss, &c.jwks, path)?,
            }
        }
        Ok(Clients { clients: file.clients })
    }

    /// Reads a client file from disk.
    pub fn load(path: &Path) -> Result<Self, ClientFileError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| ClientFileError { path: path.display().to_string(), message: e.to_string() })?;
        Self::from_json(&text, &path.display().to_string())
    }

    /// Fetches the key set of every client that publishes one (`jwks_url`), once; keys are
    /// then cached for the life of the process (restart to pick up rotated keys).
    pub async fn fetch_key_sets(&mut self, fetcher: &super::fetch::Fetcher) -> Result<(), ClientFileError> {
        for c in &mut self.clients {
            let Some(url) = c.jwks_url.clone() else { continue };
            let err = |message: String| ClientFileError { path: url.clone(), message: format!("{}: {message}", c.iss) };
            let value = fetcher.get_json(&url).await.map_err(err)?;
            let set: JwkSet = serde_json::from_value(value).map_err(|e| err(format!("not a JWK set: {e}")))?;
            check_keys(&c.iss, &set, &url)?;
            c.jwks = set;
        }
        Ok(())
    }

    /// Every client's allowed browser origins.
    pub fn origins(&self) -> impl Iterator<Item = &str> {
        self.clients.iter().flat_map(|c| c.origins.iter().map(String::as_str))
    }

    /// The client of `iss`.
    pub fn client(&self, iss: &str) -> Option<&Client> {
        self.clients.iter().find(|c| c.iss == iss)
    }

    /// Verifies a bearer token for a call to `audience` (the exact URL called) at `now` (Unix s):
    /// everything but a replay, which needs the store ([`Verified::replay_id`]).
    pub fn verify(&self, token: &str, audience: &str, now: i64) -> Result<Verified, TokenRejection> {
        let mut parts = token.split('.');
        let (Some(h), Some(c), Some(_), None) = (parts.next(), parts.next(), parts.next(), parts.next()) else {
            return Err(TokenRejection::Malformed);
        };
        let header: RawHeader = b64_json(h)?;
        let alg_name = header.alg.ok_or(TokenRejection::Malformed)?;
        if !ALGORITHMS.contains(&alg_name.as_str()) {
            return Err(TokenRejection::AlgorithmNotAllowed);
        }
        let alg: Algorithm = alg_name.parse().map_err(|_| TokenRejection::AlgorithmNotAllowed)?;
        if header.typ.as_deref().is_some_and(|t| !t.eq_ignore_ascii_case("JWT")) {
            return Err(TokenRejection::WrongType);
        }
        // The issuer picks the key set; the signature is checked before any claim is trusted.
        let peek: PeekClaims = b64_json(c)?;
        let client = self
            .client(peek.iss.as_deref().ok_or(TokenRejection::MissingClaim)?)
            .ok_or(TokenRejection::UnknownIssuer)?;
        let jwk: &Jwk =
            header.kid.as_deref().and_then(|kid| client.jwks.find(kid)).ok_or(TokenRejection::UnknownKey)?;
        let key = DecodingKey::from_jwk(jwk).map_err(|_| TokenRejection::UnknownKey)?;
        let mut v = Validation::new(alg);
        v.set_audience(&[audience]);
        v.set_issuer(&[client.iss.as_str()]);
        v.set_required_spec_claims(&["iss", "aud", "exp"]);
        v.leeway = LEEWAY_S as u64;
        v.validate_exp = false; // checked below against `now`, with the leeway
        let claims = match jsonwebtoken::decode::<Claims>(token, &key, &v) {
            Ok(t) => t.claims,
            Err(e) => {
                use jsonwebtoken::errors::ErrorKind as K;
                return Err(match e.kind() {
                    K::InvalidSignature | K::InvalidEcdsaKey | K::InvalidRsaKey(_) | K::InvalidAlgorithm => {
                        TokenRejection::BadSignature
                    }
                    K::InvalidAudience => TokenRejection::WrongAudience,
                    K::MissingRequiredClaim(_) => TokenRejection::MissingClaim,
                    K::Json(_) => TokenRejection::MissingClaim,
                    K::InvalidIssuer => TokenRejection::UnknownIssuer,
                    _ => TokenRejection::Malformed,
                });
            }
        };
        if claims.exp + LEEWAY_S < now {
            return Err(TokenRejection::Expired);
        }
        if now - claims.iat > MAX_IAT_AGE_S + LEEWAY_S || claims.iat - now > LEEWAY_S {
            return Err(TokenRejection::IssuedTooLongAgo);
        }
        if claims.jti.is_empty() {
            return Err(TokenRejection::MissingClaim);
        }
        // A replay is refused by the caller, which claims the jti in the database (shared by
        // every replica) once everything else about the token holds.
        let acceptable_until = claims.exp.max(claims.iat + MAX_IAT_AGE_S) + LEEWAY_S;
        Ok(Verified { iss: claims.iss, jti: claims.jti, acceptable_until })
    }
}
