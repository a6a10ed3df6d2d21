//! The pages' HTML (maud): the shell every page shares and the small pieces they format with.
//! maud escapes every interpolated string, so patient data can never become markup.
//!
//! Numbers and times that come from a record carry `data-field` with the record's JSON path
//! (`protocol.rate_u_per_h`, `risk.lqg.p_below_70_before_next_check` shown as a percentage with
//! `data-scale="100"`), so that the browser test can compare every one with the JSON of the
//! same record.

pub mod advice;
pub mod audit;

use maud::{DOCTYPE, Markup, PreEscaped, html};
use time::OffsetDateTime;

use crate::local_time::WardZone;

use crate::keys::Role;
use crate::service::Session;

/// A page: the header with the person and their links, then `body`.
pub fn shell(title: &str, session: Option<&Session>, body: Markup) -> Markup {
    html! {
        (DOCTYPE)
        html lang="en" {
            head {
                meta charset="utf-8";
                meta name="viewport" content="width=device-width, initial-scale=1";
                title { (title) " · glycemic-cds" }
                link rel="stylesheet" href="/ui/style.css";
            }
            body {
                header.top {
                    span.brand { "glycemic-cds" }
                    @if let Some(s) = session {
                        nav aria-label="Pages" {
                            a href="/ui" { "Patients" }
                            @if s.caller.role == Role::Auditor {
                                a href="/ui/audit" { "Audit" }
                                a href="/ui/access" { "Access log" }
                            }
                        }
                        div.who {
                            span { (who(s)) }
                            form method="post" action="/ui/logout" {
                                input type="hidden" name="csrf" value=(s.csrf);
                                button type="submit" { "Log out" }
                            }
                        }
                    }
                }
                main { (body) }
            }
        }
    }
}

/// "RN J. Smith (clinician)" or "clinician key 0123abcd…".
pub fn who(s: &Session) -> String {
    match &s.caller.user {
        Some(u) => format!("{u} ({})", s.caller.role.as_str()),
        None => format!("{} key {}", s.caller.role.as_str(), s.caller.key_id),
    }
}

/// A number as the record has it (the shortest form that reads back the same).
pub fn num(x: f64) -> String {
    format!("{x}")
}

/// A record's number with its JSON path.
pub fn field(path: &str, x: f64) -> Markup {
    html! { span data-field=(path) { (num(x)) } }
}

/// A record's probability as a percentage, with its JSON path.
pub fn percent(path: &str, p: f64) -> Markup {
    html! { span data-field=(path) data-scale="100" { (format!("{:.1}", p * 100.0)) } "%" }
}

/// A time as the ward's clock time with its zone ("03:52 CST"), machine-readable in
/// `datetime`.
pub fn clock(t: OffsetDateTime, zone: &WardZone, path: Option<&str>) -> Markup {
    html! {
        time datetime=(crate::units::rfc3339(t)) data-field=[path] { (zone.clock(t)) }
    }
}

/// A record's time as date and clock time on the ward's clock, with its JSON path.
pub fn date_time_field(t: OffsetDateTime, zone: &WardZone, path: &str) -> Markup {
    html! {
        time datetime=(crate::units::rfc3339(t)) data-field=(path) { (zone.date_clock(t)) }
    }
}

/// A time as date and clock time on the ward's clock.
pub fn date_time(t: OffsetDateTime, zone: &WardZone) -> Markup {
    html! {
        time datetime=(crate::units::rfc3339(t)) { (zone.date_clock(t)) }
    }
}

/// Parses an RFC 3339 time.
pub fn parse_time(s: &str) -> Option<OffsetDateTime> {
    OffsetDateTime::parse(s, &time::format_description::well_known::Rfc3339).ok()
}

/// A message box.
pub fn message(kind: &str, text: &str) -> Markup {
    html! { div class=(format!("message {kind}")) role=(if kind == "error" { "alert" } else { "status" }) { (text) } }
}

/// The login page, with a message when a session ended.
pub fn login(csrf: &str, notice: Option<&str>, error: Option<&str>) -> Markup {
    shell(
        "Log in",
        None,
        html! {
            div.login {
                h1 { "Log in" }
                @if let Some(n) = notice { (message("info", n)) }
                @if let Some(e) = error { (message("error", e)) }
                form.stack method="post" action="/ui/login" {
                    input type="hidden" name="csrf" value=(csrf);
                    div {
                        label for="key" { "Your API key " span.hint { "(clinician or auditor; begins gcds_)" } }
                        input #key type="password" name="key" autocomplete="off" required;
                    }
                    button.primary type="submit" { "Log in" }
                }
                p.note {
                    "The key is checked and then forgotten: the browser keeps only a session cookie, which ends after 15 minutes without activity, after 12 hours, or when you log out."
                }
            }
        },
    )
}

/// A page that says what went wrong.
pub fn error_page(title: &str, text: &str, session: Option<&Session>) -> Markup {
    shell(
        title,
        session,
        html! { h1 { (title) } (message("error", text)) p { a href="/ui" { "Back to the start page" } } },
    )
}

/// Raw trusted markup (the service's own SVG).
pub fn trusted(svg: String) -> PreEscaped<String> {
    PreEscaped(svg)
}
