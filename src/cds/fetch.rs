//! Fetching a prefetch key the EHR did not send: the search of its template, from the call's
//! `fhirServer`, with the call's access token (reqwest, 5 s per request). Only servers on the
//! client's allow-list are contacted, over https unless `--allow-http-fhir` (tests on
//! loopback); `Bundle.link` `next` pages are followed on the same server.

use std::time::Duration;

use serde_json::{Value, json};

/// Longest a FHIR request may take.
pub const TIMEOUT: Duration = Duration::from_secs(5);
/// Most pages followed for one search.
pub const MAX_PAGES: usize = 20;

/// The HTTP client for FHIR servers.
#[derive(Debug, Clone)]
pub struct Fetcher {
    client: reqwest::Client,
    allow_http: bool,
}

impl Fetcher {
    /// A fetcher; `allow_http` permits plain-HTTP FHIR servers (for tests on loopback).
    pub fn new(allow_http: bool) -> Self {
        let client = reqwest::Client::builder()
            .timeout(TIMEOUT)
            .redirect(reqwest::redirect::Policy::none())
            .build()
            .unwrap_or_default();
        Fetcher { client, allow_http }
    }

    /// Runs `search` (a template with the patient filled in) on `base`, following `next` pages;
    /// the entries of all pages in one searchset Bundle. Errors are in words, never with the
    /// token.
    pub async fn search(&self, base: &str, token: &str, search: &str, allowed: &[String]) -> Result<Value, String> {
        let base = base.trim_end_matches('/');
        if !allowed.iter().any(|a| a.trim_end_matches('/') == base) {
            return Err(format!("the fhirServer {base} is not on this client's list of FHIR servers"));
        }
        if !(base.starts_with("https://") || (self.allow_http && base.starts_with("http://"))) {
            return Err(format!("the fhirServer {base} is not https"));
        }
        let mut url = format!("{base}/{search}");
        let mut entries = Vec::new();
        for _ in 0..MAX_PAGES {
            let resp = self
                .client
                .get(&url)
                .bearer_auth(token)
                .header(reqwest::header::ACCEPT, "application/fhir+json")
                .send()
                .await
                .map_err(|e| format!("the FHIR server could not be reached ({})", e.without_url()))?;
            let status = resp.status();
            let body: Value =
                resp.json().await.map_err(|_| format!("the FHIR server's answer ({status}) is not JSON"))?;
            if body.get("resourceType").and_then(Value::as_str) == Some("OperationOutcome") || !status.is_success() {
                let why: Vec<&str> = body
                    .get("issue")
                    .and_then(Value::as_array)
                    .map(|a| a.iter().filter_map(|i| i.get("diagnostics").and_then(Value::as_str)).collect())
                    .unwrap_or_default();
                return Err(format!("the FHIR server answered {status}: {}", why.join("; ")));
            }
            if let Some(e) = body.get("entry").and_then(Value::as_array) {
                entries.extend(e.iter().cloned());
            }
            let next = body
                .get("link")
                .and_then(Value::as_array)
                .and_then(|links| links.iter().find(|l| l.get("relation").and_then(Value::as_str) == Some("next")))
                .and_then(|l| l.get("url").and_then(Value::as_str));
            match next {
                Some(n) if n.starts_with(base) => url = n.to_string(),
                Some(_) => return Err("the FHIR server's next page is on another server".into()),
                None => return Ok(json!({ "resourceType": "Bundle", "type": "searchset", "entry": entries })),
            }
        }
        Err(format!("the FHIR search needed more than {MAX_PAGES} pages"))
    }
}

impl Fetcher {
    /// A JSON document from `url` (https unless plain HTTP is allowed), e.g. a client's JWKS.
    pub async fn get_json(&self, url: &str) -> Result<Value, String> {
        if !(url.starts_with("https://") || (self.allow_http && url.starts_with("http://"))) {
            return Err(format!("{url} is not https"));
        }
        let resp = self
            .client
            .get(url)
            .send()
            .await
            .map_err(|e| format!("{url} could not be reached ({})", e.without_url()))?;
        let status = resp.status();
        if !status.is_success() {
            return Err(format!("{url} answered {status}"));
        }
        resp.json().await.map_err(|_| format!("{url} did not answer JSON"))
    }
}

/// The search of a prefetch key for a patient (the template with `{{context.patientId}}`
/// filled in, the id percent-encoded).
pub fn search_for(template: &str, patient_id: &str) -> String {
    template.replace("{{context.patientId}}", &crate::units::percent_encode(patient_id))
}
