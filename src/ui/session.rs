//! Cookies and the session of a page request.
//!
//! Two cookies, both `HttpOnly; Secure; SameSite=Strict; Path=/ui`: `gcds_session` (the session
//! id, 12 h) and `gcds_login` (the login form's secret, 30 min). Browsers keep `Secure` cookies
//! on `http://127.0.0.1` and `localhost`, so tests run without TLS; production runs behind TLS.

use axum::extract::FromRequestParts;
use axum::http::HeaderMap;
use axum::http::header::COOKIE;
use axum::http::request::Parts;
use time::OffsetDateTime;

use super::UiError;
use crate::http::AppState;
use crate::service::{SESSION_MAX_MS, Session, SessionEnded};

/// The session cookie.
pub const SESSION_COOKIE: &str = "gcds_session";
/// The login form's cookie.
pub const LOGIN_COOKIE: &str = "gcds_login";
/// Lifetime of the login form's cookie (s).
const LOGIN_COOKIE_S: i64 = 1800;

/// The value of cookie `name` in the request, if sent once and well-formed.
pub fn cookie<'a>(headers: &'a HeaderMap, name: &str) -> Option<&'a str> {
    let mut found = None;
    for value in headers.get_all(COOKIE) {
        let Ok(text) = value.to_str() else { continue };
        for pair in text.split(';') {
            if let Some((k, v)) = pair.trim().split_once('=')
                && k == name
            {
                if found.is_some() {
                    // Two cookies of one name: one was planted; trust neither.
                    return None;
                }
                found = Some(v);
            }
        }
    }
    found.filter(|v| {
        !v.is_empty() && v.len() <= 128 && v.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'_')
    })
}

fn set(name: &str, value: &str, max_age_s: i64) -> String {
    format!("{name}={value}; Path=/ui; Max-Age={max_age_s}; HttpOnly; Secure; SameSite=Strict")
}

/// `Set-Cookie` for a new session.
pub fn session_cookie(value: &str) -> String {
    set(SESSION_COOKIE, value, SESSION_MAX_MS / 1000)
}

/// `Set-Cookie` for the login form's secret.
pub fn login_cookie(value: &str) -> String {
    set(LOGIN_COOKIE, value, LOGIN_COOKIE_S)
}

/// `Set-Cookie` that removes a cookie.
pub fn clear_cookie(name: &str) -> String {
    set(name, "", 0)
}

/// The open session of a page request; without one the page answers with the login form.
#[derive(Debug, Clone)]
pub struct UiSession(pub Session);

impl FromRequestParts<AppState> for UiSession {
    type Rejection = UiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, Self::Rejection> {
        let Some(value) = cookie(&parts.headers, SESSION_COOKIE) else {
            return Err(UiError::LoginNeeded(SessionEnded::Missing));
        };
        match state.service.session(value, OffsetDateTime::now_utc()).await? {
            Ok(s) => Ok(UiSession(s)),
            Err(why) => Err(UiError::LoginNeeded(why)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderValue;

    #[test]
    fn a_cookie_is_read_only_when_sent_once_and_well_formed() {
        let mut h = HeaderMap::new();
        h.insert(COOKIE, HeaderValue::from_static("a=1; gcds_session=abc_DEF-9; b=2"));
        assert_eq!(cookie(&h, SESSION_COOKIE), Some("abc_DEF-9"));
        h.insert(COOKIE, HeaderValue::from_static("gcds_session=x; gcds_session=y"));
        assert_eq!(cookie(&h, SESSION_COOKIE), None, "two of one name");
        h.insert(COOKIE, HeaderValue::from_static("gcds_session=<script>"));
        assert_eq!(cookie(&h, SESSION_COOKIE), None);
        h.insert(COOKIE, HeaderValue::from_static("gcds_session="));
        assert_eq!(cookie(&h, SESSION_COOKIE), None);
    }

    #[test]
    fn cookies_are_http_only_secure_strict_and_scoped_to_the_pages() {
        let c = session_cookie("v");
        for part in ["HttpOnly", "Secure", "SameSite=Strict", "Path=/ui", "Max-Age=43200"] {
            assert!(c.contains(part), "{c}");
        }
        assert!(clear_cookie(SESSION_COOKIE).contains("Max-Age=0"));
    }
}
