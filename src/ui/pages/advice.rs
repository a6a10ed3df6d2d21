//! The clinician's pages: the start page, a patient's recommendations, and one recommendation
//! with both advices, its basis, its picture and the feedback form.

use crate::local_time::WardZone;
use maud::{Markup, html};

use super::{clock, date_time, field, message, num, parse_time, percent, shell, trusted};
use crate::service::{RecordView, Session};
use crate::window::WindowRequest;
use crate::wire::{FeedbackView, GuardOut, HoldSection, LqgSection, Recommendation, RecommendationResponse, RiskOut};
use crate::wording::Wording;

/// The start page: find a patient, and the latest recommendations.
pub fn home(session: &Session, zone: &WardZone, latest: &[(RecommendationResponse, Option<FeedbackView>)]) -> Markup {
    shell(
        "Patients",
        Some(session),
        html! {
            h1 { "Patients" }
            form.filters method="get" action="/ui/patients" role="search" {
                div {
                    label for="patient_id" { "Patient id" }
                    input #patient_id type="text" name="patient_id" required maxlength="128";
                }
                div { button.primary type="submit" { "Open" } }
            }
            h2 { "Latest recommendations" }
            (list_table(latest, true, zone))
        },
    )
}

/// A patient's recommendations, newest first.
pub fn patient(
    session: &Session,
    zone: &WardZone,
    patient_id: &str,
    items: &[(RecommendationResponse, Option<FeedbackView>)],
    next: Option<String>,
) -> Markup {
    shell(
        &format!("Patient {patient_id}"),
        Some(session),
        html! {
            h1 { "Patient " span #patient-id { (patient_id) } }
            @if items.is_empty() { p { "No recommendations for this patient id." } }
            @else { (list_table(items, false, zone)) }
            @if let Some(c) = next {
                p.pager { a href=(format!("/ui/patients/{}?cursor={c}", encode(patient_id))) { "Older recommendations" } }
            }
        },
    )
}

/// Percent-encodes a path segment.
pub fn encode(s: &str) -> String {
    crate::units::percent_encode(s)
}

fn model_rate(r: &Recommendation) -> String {
    match &r.lqg {
        LqgSection::Available { rate_u_per_h, .. } => format!("{} U/h", num(*rate_u_per_h)),
        LqgSection::Unavailable { reason, .. } => format!("none ({})", reason.replace('_', " ")),
    }
}

/// The clinical rules that held the model's rate, in a nurse's words.
fn held_by(r: &Recommendation) -> String {
    let words = |code: &str| match code {
        "falling_bg" => Some("falling BG"),
        "recent_low" => Some("recent low"),
        "nutrition_reduced" => Some("nutrition cut"),
        "chart_safety_action" => Some("the chart's action"),
        "confirm_latest_reading" => Some("reading to repeat"),
        "hypoglycaemia_guard" => Some("low BG"),
        _ => None,
    };
    let mut held: Vec<&str> = guards_of(r).iter().filter_map(|g| words(&g.code)).collect();
    held.dedup();
    held.join(", ")
}

fn guards_of(r: &Recommendation) -> Vec<&GuardOut> {
    match &r.lqg {
        LqgSection::Available { guards, .. } => guards.iter().collect(),
        LqgSection::Unavailable { .. } => Vec::new(),
    }
}

/// Feedback state in words.
pub fn feedback_state(f: Option<&FeedbackView>) -> String {
    match f {
        None => "no feedback yet".into(),
        Some(f) if f.outcome == crate::wire::FeedbackOutcome::Accepted => match f.arm {
            Some(crate::wire::Arm::Lqg) => "accepted: model's rate".into(),
            Some(crate::wire::Arm::Protocol) => "accepted: chart's rate".into(),
            None => "accepted".into(),
        },
        Some(f) => format!("overridden: {} U/h", f.rate_given_u_per_h.map_or("?".into(), num)),
    }
}

/// The list of recommendations (with the patient column on the start page).
pub fn list_table(
    items: &[(RecommendationResponse, Option<FeedbackView>)],
    with_patient: bool,
    zone: &WardZone,
) -> Markup {
    html! {
        div.scroll {
            table {
                thead { tr {
                    th scope="col" { "Decision time" }
                    @if with_patient { th scope="col" { "Patient" } }
                    th scope="col" { "Chart" }
                    th.num scope="col" { "Chart advice" }
                    th.num scope="col" { "Model advice" }
                    th scope="col" { "Held by" }
                    th scope="col" { "Feedback" }
                } }
                tbody {
                    @for (item, fb) in items {
                        @let r = &item.recommendation;
                        tr {
                            td { a href=(format!("/ui/recommendations/{}", item.id)) { (date_time(r.decision_time, zone)) } }
                            @if with_patient {
                                td { a href=(format!("/ui/patients/{}", encode(&r.patient_id))) { (r.patient_id) } }
                            }
                            td { (r.protocol.id) }
                            td.num { (num(r.protocol.rate_u_per_h)) " U/h" }
                            td.num { (model_rate(r)) }
                            td { (held_by(r)) }
                            td { (feedback_state(fb.as_ref())) }
                        }
                    }
                }
            }
        }
    }
}

/// A risk's rows; `after_low` leaves out the chance of a high (no insulin talk after a low).
fn risk_rows(prefix: &str, r: &RiskOut, w: &Wording, after_low: bool) -> Markup {
    let (b70, b80, a250) = (w.bg(70.0), w.bg(80.0), w.bg(250.0));
    html! {
        // What the next reading can confirm first (R4), then the largest chance before it.
        @if let Some(p) = r.p_below_70_at_next_check {
            dt { "Chance of BG below " (b70) " at its next check" }
            dd { (percent(&format!("{prefix}.p_below_70_at_next_check"), p)) }
        }
        @if let Some(p) = r.p_below_80_at_next_check {
            dt { "Chance of BG below " (b80) " at its next check" }
            dd { (percent(&format!("{prefix}.p_below_80_at_next_check"), p)) }
        }
        dt { "Chance of BG below " (b70) " before its next check" }
        dd { (percent(&format!("{prefix}.p_below_70_before_next_check"), r.p_below_70_before_next_check)) }
        dt { "Chance of BG below " (b80) " before its next check" }
        dd { (percent(&format!("{prefix}.p_below_80_before_next_check"), r.p_below_80_before_next_check)) }
        @if !after_low {
            dt { "Chance of BG above " (a250) " at its next check" }
            dd { (percent(&format!("{prefix}.p_above_250_at_next_check"), r.p_above_250_at_next_check)) }
        }
    }
}

/// The words of a record: its unit as sent, the ward's clock.
pub fn wording<'a>(r: &Recommendation, zone: &'a WardZone) -> Wording<'a> {
    Wording::new(zone, r.decision_time, r.glucose_unit_sent.unwrap_or_default())
}

fn protocol_card(r: &Recommendation, o: &WardZone, charts_name: Option<&str>) -> Markup {
    let p = &r.protocol;
    let w = wording(r, o);
    let (risk, after_low) = match &r.lqg {
        LqgSection::Available { risk: Some(risk), .. } => (Some(risk.protocol), risk.after_low),
        _ => (None, false),
    };
    let alert = p.dextrose_g.is_some() || p.hold.is_some() || p.call_physician;
    html! {
        section.advice.protocol aria-labelledby="protocol-advice" {
            h2 #protocol-advice { "Chart advice " span.note { "(chart " (p.id) @if let Some(n) = charts_name { ": " (n) } ")" } }
            @if let Some(action) = &p.action {
                p.action class=[alert.then_some("alert")] data-text="protocol.action" { (action) }
            }
            div.rate { (field("protocol.rate_u_per_h", p.rate_u_per_h)) small { " U/h" } }
            dl {
                dt { "Chart's next BG check" } dd { (clock(p.next_check_at, o, Some("protocol.next_check_at"))) }
                @match &p.hold {
                    Some(HoldSection::Stopped) => { dt { "Insulin" } dd.alert { "stop the infusion" } }
                    Some(HoldSection::Timed { minutes, then_rate_u_per_h, restart_at }) => {
                        dt { "Insulin" }
                        dd.alert {
                            "hold for " (field("protocol.hold.minutes", *minutes)) " min, then "
                            (field("protocol.hold.then_rate_u_per_h", *then_rate_u_per_h)) " U/h at "
                            (clock(*restart_at, o, Some("protocol.hold.restart_at")))
                        }
                    }
                    None => {}
                }
                @if let Some(b) = p.bolus_u { dt { "IV bolus" } dd { (field("protocol.bolus_u", b)) " U" } }
                @if let Some(d) = p.dextrose_g {
                    dt { "Dextrose" }
                    dd.alert { "give " (field("protocol.dextrose_g", d)) " g D50 (" (format!("{:.0}", d * crate::protocol::D50_ML_PER_G)) " mL)" }
                }
                dt { "Call the physician" } dd class=[p.call_physician.then_some("alert")] { (if p.call_physician { "yes" } else { "no" }) }
                @if let Some(risk) = risk { (risk_rows("lqg.risk.protocol", &risk, &w, after_low)) }
            }
            p.rule { span.note { "Rule: " } span data-text="protocol.rule" { (p.rule) } }
        }
    }
}

fn model_card(r: &Recommendation, o: &WardZone) -> Markup {
    let w = wording(r, o);
    match &r.lqg {
        LqgSection::Available { rate_u_per_h, next_check_at, dextrose_g, risk, .. } => {
            html! {
                section.advice.model aria-labelledby="model-advice" {
                    h2 #model-advice { "Model advice" }
                    div.rate { (field("lqg.rate_u_per_h", *rate_u_per_h)) small { " U/h" } }
                    dl {
                        dt { "Model's next BG check" }
                        dd { (clock(next_check_at.unwrap_or(r.next_check_at), o, Some("lqg.next_check_at"))) }
                        @if let Some(d) = dextrose_g { dt { "Dextrose" } dd.alert { "give the chart's " (field("lqg.dextrose_g", *d)) " g D50" } }
                        dt { "Call the physician" } dd class=[r.protocol.call_physician.then_some("alert")] { (if r.protocol.call_physician { "yes (the chart says so)" } else { "no" }) }
                        @if let Some(risk) = risk { (risk_rows("lqg.risk.lqg", &risk.lqg, &w, risk.after_low)) }
                    }
                }
            }
        }
        LqgSection::Unavailable { message, .. } => html! {
            section.advice.model aria-labelledby="model-advice" {
                h2 #model-advice { "Model advice" }
                p.unavailable { "No model advice" }
                p { (message) }
                p { "Follow the chart's advice." }
            }
        },
    }
}

/// One recommendation: both advices, why, the picture, the data, the model, the audit record
/// and the feedback form.
pub fn recommendation(
    session: &Session,
    zone: &WardZone,
    v: &RecordView,
    window: &WindowRequest,
    svg: String,
    form_error: Option<&str>,
    chart_name: Option<&str>,
) -> Markup {
    let r = &v.record.recommendation;
    let o = zone;
    // The late margin the record's risk figures were computed with (the default under the
    // paper's controller, which has no risk settings of its own).
    let late_min = v
        .record
        .settings
        .as_ref()
        .and_then(|s| s.pointer("/controller/risk/late_margin_h"))
        .and_then(serde_json::Value::as_f64)
        .unwrap_or(crate::control::RiskSettings::default().late_margin_h)
        * 60.0;
    html! {
        (shell(&format!("Advice for {}", r.patient_id), Some(session), html! {
            h1 {
                "Patient " a #patient-id href=(format!("/ui/patients/{}", super::advice::encode(&r.patient_id))) { (r.patient_id) }
                ": advice at " (super::date_time_field(r.decision_time, o, "decision_time"))
            }
            p.note { "Times are the ward's clock (" (o.describe(r.decision_time)) "). BG in " (wording(r, o).unit().symbol()) ". Chart " (r.protocol.id) " version " (r.protocol.version) "." }
            @if !r.warnings.is_empty() {
                ul.guards aria-label="Warnings" {
                    @for (k, w) in r.warnings.iter().enumerate() {
                        li { strong { "Warning: " } span data-text=(format!("warnings.{k}.message")) { (w.message) } }
                    }
                }
            }
            div.advices { (protocol_card(r, o, chart_name)) (model_card(r, o)) }
            @if matches!(r.lqg, LqgSection::Available { risk: Some(_), .. }) {
                p.note { "Each advice's chances are at its own next check: \u{201c}before its next check\u{201d} is the largest chance at any time from now to that check and " (format!("{late_min:.0}")) " min after it, in case the check is late; \u{201c}at its next check\u{201d} is the chance at that time." }
                @if let Some(p) = provenance(v) {
                    p.note #risk-provenance { (p) }
                }
            }
            (why(r))
            h2 { "Picture" }
            div.chart { (trusted(svg)) }
            (data_used(window, o, r))
            (model_section(r, prior_name(v)))
            (audit_section(v, o))
            (feedback_section(session, v, form_error, o))
        }))
    }
}

fn why(r: &Recommendation) -> Markup {
    // The clinical rules, then what shaped the rate unless a rule overrode it (the rest is in
    // the model details).
    let all = guards_of(r);
    let owned: Vec<GuardOut> = all.iter().map(|g| (*g).clone()).collect();
    let shaping = crate::cds::nurse_shaping_guards(&owned);
    let guards: Vec<(usize, &GuardOut)> = all
        .iter()
        .enumerate()
        .filter(|(_, g)| {
            crate::cds::CLINICAL_GUARDS.contains(&g.code.as_str()) || shaping.iter().any(|s| s.code == g.code)
        })
        .map(|(k, g)| (k, *g))
        .collect();
    html! {
        h2 { "Why the model's rate" }
        @if guards.is_empty() { p { "Nothing held or shaped the model's rate." } }
        @else {
            ul.guards {
                @for (k, g) in guards.iter().copied() {
                    li {
                        @if g.binding { strong { "Set the rate: " } }
                        span data-text=(format!("lqg.guards.{k}.message")) { (g.message) }
                    }
                }
            }
        }
    }
}

/// Where the record's risk settings came from, in words: what a clinician needs to know to
/// trust "5% chance" (`risk-aware.md` R3).
fn provenance(v: &RecordView) -> Option<String> {
    let settings = v.record.settings.as_ref()?;
    let p = settings.get("risk_settings_provenance")?;
    let risk = settings.pointer("/controller/risk");
    let day = p["created"].as_str().map(|c| c.get(..10).unwrap_or(c)).unwrap_or("an unknown date");
    let learned = format!(
        "{} pairs of a decision and the next BG, of {} patients ({}; {})",
        p["pairs"].as_u64().unwrap_or(0),
        p["patients"].as_u64().unwrap_or(0),
        p["source"].as_str().unwrap_or("unknown source"),
        day,
    );
    Some(spread_words(risk, &learned) + &recalibration_words(risk.and_then(|r| r.get("recalibration"))))
}

/// What the chances' spread carries, in words, and what it was learned on (`learned`): the whole
/// fit's uncertainty (all four parameters; the default since engine msg-lqg 8), or insulin
/// sensitivity's alone (`"spread": "beta_only"`, and records made before the field existed).
fn spread_words(risk: Option<&serde_json::Value>, learned: &str) -> String {
    let number = |k: &str| risk.and_then(|r| r.get(k)).and_then(serde_json::Value::as_f64);
    let spread = risk.and_then(|r| r.get("spread")).and_then(|s| s.as_str()).unwrap_or("beta_only");
    let drift = number("omega_per_sqrt_h").map_or(String::new(), |w| format!(", with a drift of {w} per \u{221a}h"));
    if spread == "beta_only" {
        format!(
            "The spread of these chances over insulin sensitivity was learned from {learned}{}.",
            match (number("omega_per_sqrt_h"), number("se_scale")) {
                (Some(w), Some(k)) => format!(": drift {w} per \u{221a}h, {:.0}% of the fit's uncertainty", 100.0 * k),
                _ => String::new(),
            }
        )
    } else {
        format!(
            "These chances carry the uncertainty of the whole fit: all four of the model's parameters, as this window's data and the prior leave them ({:.0}% of that uncertainty){drift}; the settings were learned from {learned}.",
            100.0 * number("covariance_scale").unwrap_or(1.0)
        )
    }
}

/// The ward's recalibration of the low figures, in words (`risk-aware.md` R11); empty without
/// one.
fn recalibration_words(r: Option<&serde_json::Value>) -> String {
    let Some(r) = r else { return String::new() };
    let learned: Vec<String> = [("below_70", 70), ("below_80", 80)]
        .iter()
        .filter_map(|(key, limit)| {
            let m = r.get(*key)?;
            Some(format!(
                "below {limit} mg/dL from {} pairs with {} such readings",
                m["pairs"].as_u64().unwrap_or(0),
                m["events"].as_u64().unwrap_or(0)
            ))
        })
        .collect();
    if learned.is_empty() {
        return String::new();
    }
    format!(
        " The chances of a low are recalibrated to this ward's outcomes ({}), each taken at the upper end of its 90% band.",
        learned.join("; ")
    )
}

/// Which prior the record's fit used, in words: the shipped population prior (engine msg-lqg 7
/// on, the default) or a ward's own.
fn prior_name(v: &RecordView) -> &'static str {
    let source =
        v.record.settings.as_ref().and_then(|s| s.pointer("/prior_provenance/source")).and_then(|s| s.as_str());
    match source {
        Some(s) if s.starts_with(crate::advice::POPULATION_PRIOR_SOURCE) => {
            "the shipped population prior (not this ward's)"
        }
        _ => "the ward's prior",
    }
}

fn data_used(w: &WindowRequest, o: &WardZone, r: &Recommendation) -> Markup {
    let t = |s: &str| parse_time(s).map_or_else(|| html! { (s) }, |t| date_time(t, o));
    let excluded = |s: &str| parse_time(s).is_some_and(|at| r.excluded_readings.iter().any(|x| x.time == at));
    html! {
        h2 { "Data used (the last 24 h as received)" }
        div.columns {
            div.scroll {
                table {
                    caption { "Blood glucose" }
                    thead { tr { th scope="col" { "Time" } th.num scope="col" { "Value" } th scope="col" { "Unit" } th scope="col" { "Note" } } }
                    tbody { @for (k, g) in w.glucose.iter().enumerate() {
                        tr {
                            td { (t(&g.time)) } td.num { (field(&format!("window.glucose.{k}.value"), g.value)) } td { (g.unit) }
                            td { @if excluded(&g.time) { "left out of the model's fit" } }
                        }
                    } }
                }
            }
            div.scroll {
                table {
                    caption { "Insulin infusion" }
                    thead { tr { th scope="col" { "From" } th.num scope="col" { "Rate (U/h)" } } }
                    tbody { @for (k, i) in w.insulin.iter().enumerate() {
                        tr { td { (t(&i.time)) } td.num { (field(&format!("window.insulin.{k}.rate_u_per_h"), i.rate_u_per_h)) } }
                    } }
                }
            }
            div.scroll {
                table {
                    caption { "Nutrition" }
                    thead { tr { th scope="col" { "From" } th scope="col" { "Route" } th.num scope="col" { "Rate (mL/h)" } th.num scope="col" { "Carbohydrate (g/L)" } } }
                    tbody { @for (k, n) in w.nutrition.iter().enumerate() {
                        tr {
                            td { (t(&n.time)) @if n.planned { " (planned)" } }
                            td { (n.route.unwrap_or_default().words()) }
                            td.num { (field(&format!("window.nutrition.{k}.rate_ml_per_h"), n.rate_ml_per_h)) }
                            td.num { @if let Some(c) = n.carbs_g_per_l { (field(&format!("window.nutrition.{k}.carbs_g_per_l"), c)) } @else { "140 (default)" } }
                        }
                    } }
                }
            }
            (doses_used(w, o))
            @if !w.dextrose.is_empty() {
                div.scroll {
                    table {
                        caption { "Dextrose (glucose input to the model)" }
                        thead { tr { th scope="col" { "Given" } th.num scope="col" { "Amount" } } }
                        tbody { @for (k, d) in w.dextrose.iter().enumerate() {
                            tr {
                                @if let (Some(time), Some(g)) = (&d.time, d.grams) {
                                    td { (t(time)) " (bolus)" }
                                    td.num { (field(&format!("window.dextrose.{k}.grams"), g)) " g" }
                                } @else {
                                    td {
                                        @if let Some(start) = &d.start { (t(start)) }
                                        " to "
                                        @if let Some(end) = &d.end { (t(end)) } @else { "now" }
                                        " (infusion)"
                                    }
                                    td.num {
                                        @if let Some(r) = d.grams_per_h { (field(&format!("window.dextrose.{k}.grams_per_h"), r)) }
                                        " g/h"
                                    }
                                }
                            }
                        } }
                    }
                }
            }
        }
    }
}

fn doses_used(w: &WindowRequest, o: &WardZone) -> Markup {
    let t = |s: &str| parse_time(s).map_or_else(|| html! { (s) }, |t| date_time(t, o));
    html! {
        @if !w.insulin_boluses.is_empty() {
            div.scroll { table {
                caption { "IV insulin boluses" }
                thead { tr { th scope="col" { "Given" } th.num scope="col" { "Units" } } }
                tbody { @for (k, b) in w.insulin_boluses.iter().enumerate() {
                    tr { td { (t(&b.time)) } td.num { (field(&format!("window.insulin_boluses.{k}.units"), b.units)) } }
                } }
            } }
        }
        @if !w.subcutaneous_insulin.is_empty() {
            div.scroll { table {
                caption { "Subcutaneous insulin" }
                thead { tr { th scope="col" { "Given" } th scope="col" { "Kind" } th.num scope="col" { "Units" } } }
                tbody { @for (k, d) in w.subcutaneous_insulin.iter().enumerate() {
                    tr { td { (t(&d.time)) } td { (d.kind.words()) } td.num { (field(&format!("window.subcutaneous_insulin.{k}.units"), d.units)) } }
                } }
            } }
        }
    }
}

fn model_section(r: &Recommendation, prior_name: &str) -> Markup {
    html! {
        details.model-details {
        summary { "Model details " span.note { "(for physicians and auditors)" } }
        @match &r.lqg {
            LqgSection::Available { controller, paper_rate_u_per_h, guards, .. } => p {
                "Controller: " (controller.as_deref().unwrap_or("LQG")) " LQG"
                @if let Some(p) = paper_rate_u_per_h { "; the paper's controller would give " (field("lqg.paper_rate_u_per_h", *p)) " U/h" }
                "."
                @if !guards.is_empty() {
                    " Guards: " (guards.iter().map(|g| match g.value_u_per_h { Some(v) => format!("{} ({v} U/h)", g.code), None => g.code.clone() }).collect::<Vec<_>>().join(", ")) "."
                }
            },
            LqgSection::Unavailable { controller, reason, .. } => p { "Controller: " (controller.as_deref().unwrap_or("LQG")) " LQG; unavailable: " code { (reason) } "." },
        }
        @if !r.warnings.is_empty() { p { "Warning codes: " (r.warnings.iter().map(|w| w.code.as_str()).collect::<Vec<_>>().join(", ")) "." } }
        @match &r.model {
            None => p { "No model: fewer than 2 BG values." },
            Some(m) => div.scroll { table {
                tbody {
                    tr { th scope="row" { "Basal glucose G_b" } td.num { (field("model.params.basal_glucose_mg_dl", m.params.basal_glucose_mg_dl)) " mg/dL" } }
                    tr { th scope="row" { "Relaxation rate gamma" } td.num { (field("model.params.gamma_per_h", m.params.gamma_per_h)) " per h" } }
                    tr { th scope="row" { "Noise sigma" } td.num { (field("model.params.sigma_mg_dl", m.params.sigma_mg_dl)) " mg/dL" } }
                    tr { th scope="row" { "Insulin effect beta" } td.num { (field("model.params.beta_mg_dl_per_u", m.params.beta_mg_dl_per_u)) " mg/dL per U" } }
                    tr { th scope="row" { "BG values used" } td.num { (field("model.bg_values_used", m.bg_values_used as f64)) } }
                    @if let Some(h) = r.glucose_span_h {
                        tr { th scope="row" { "Hours of BG data the fit saw" } td.num { (field("glucose_span_h", h)) " h (first to last BG)" } }
                    }
                    tr { th scope="row" { "Fit converged" } td.num { (if m.converged { "yes" } else { "no" }) } }
                    @if let LqgSection::Available { state_estimate_mg_dl, state_sd_mg_dl, target_mg_dl, steady_state_rate_u_per_h, gain, .. } = &r.lqg {
                        tr { th scope="row" { "BG estimate now" } td.num { (field("lqg.state_estimate_mg_dl", *state_estimate_mg_dl)) " ± " (field("lqg.state_sd_mg_dl", *state_sd_mg_dl)) " mg/dL" } }
                        tr { th scope="row" { "Controller's target" } td.num { (field("lqg.target_mg_dl", *target_mg_dl)) " mg/dL" } }
                        tr { th scope="row" { "Steady-state rate" } td.num { (field("lqg.steady_state_rate_u_per_h", *steady_state_rate_u_per_h)) " U/h" } }
                        tr { th scope="row" { "Gain K" } td.num { (field("lqg.gain", *gain)) " (U/h) per mg/dL" } }
                    }
                }
            } },
        }
        @if let Some(m) = &r.model {
            @if let Some(prior) = &m.prior {
                p { strong { "Fit: " } span #fit-prior { "with " (prior_name) ", which carried " (format!("{:.0}%", 100.0 * prior.share_of_ln_beta_information)) " of what is known of this patient's insulin effect" } }
            }
            @for (k, w) in m.warnings.iter().enumerate() {
                p { strong { "Fit: " } span data-text=(format!("model.warnings.{k}.message")) { (w.message) } }
            }
        }
        p.note { "Engine " (r.engine_version) "." }
        }
    }
}

/// A stored RFC 3339 time on the ward's clock (as stored when it does not parse).
fn stored_time(s: &str, o: &WardZone) -> Markup {
    parse_time(s).map_or_else(|| html! { (s) }, |t| date_time(t, o))
}

fn audit_section(v: &RecordView, o: &WardZone) -> Markup {
    html! {
        h2 { "Audit record" }
        div.scroll { table { tbody {
            tr { th scope="row" { "Sequence" } td { span data-field="audit.sequence" { (v.audit.sequence) } } }
            tr { th scope="row" { "Hash" } td { code data-text="audit.hash" { (v.audit.hash) } } }
            tr { th scope="row" { "Posted by key" } td { code { (v.record.key_id) } } }
            tr { th scope="row" { "Recorded at" } td { (stored_time(&v.record.created_at, o)) } }
            tr { th scope="row" { "Request id" } td { code { (v.record.request_id) } } }
            tr { th scope="row" { "Recommendation id" } td { code #recommendation-id { (v.record.id) } } }
        } } }
    }
}

fn feedback_section(session: &Session, v: &RecordView, form_error: Option<&str>, o: &WardZone) -> Markup {
    let r = &v.record.recommendation;
    let current = v.feedback.iter().rfind(|f| f.superseded_by.is_none());
    let model = match &r.lqg {
        LqgSection::Available { rate_u_per_h, .. } => Some(*rate_u_per_h),
        LqgSection::Unavailable { .. } => None,
    };
    let can_give = session.caller.role == crate::keys::Role::Clinician;
    html! {
        h2 #feedback { "Feedback" }
        @if v.feedback.is_empty() { p { "No feedback yet." } }
        @else {
            div.scroll { table #feedback-history {
                thead { tr {
                    th scope="col" { "When" } th scope="col" { "Outcome" } th scope="col" { "Reason" }
                    th scope="col" { "By" } th scope="col" { "Sequence" } th scope="col" { "State" }
                } }
                tbody { @for (k, f) in v.feedback.iter().enumerate() {
                    tr {
                        td { (stored_time(&f.created_at, o)) }
                        td { (feedback_state(Some(f))) }
                        td data-text=[f.reason.is_some().then(|| format!("feedback.{k}.reason"))] { (f.reason.as_deref().unwrap_or("")) }
                        td { (f.user.as_deref().unwrap_or(&f.key_id)) }
                        td { span data-field=(format!("feedback.{k}.audit.sequence")) { (f.audit.sequence) } }
                        td { (if f.superseded_by.is_some() { "corrected" } else { "current" }) }
                    }
                } }
            } }
        }
        @if let Some(e) = form_error { (message("error", e)) }
        @if can_give {
            form.stack method="post" action=(format!("/ui/recommendations/{}/feedback", v.record.id)) {
                input type="hidden" name="csrf" value=(session.csrf);
                @if let Some(c) = current { input type="hidden" name="corrects" value=(c.id); }
                fieldset {
                    legend { @if current.is_some() { "Correct the feedback: what was done?" } @else { "What was done?" } }
                    @if let Some(m) = model {
                        label { input type="radio" name="choice" value="accept_lqg" required; "Gave the model's rate, " (field("lqg.rate_u_per_h", m)) " U/h" }
                    }
                    label { input type="radio" name="choice" value="accept_protocol" required; "Gave the chart's rate, " (field("protocol.rate_u_per_h", r.protocol.rate_u_per_h)) " U/h" }
                    label { input type="radio" name="choice" value="override" required; "Gave another rate (enter it and why)" }
                }
                div {
                    label for="rate" { "Rate given (U/h) " span.hint { "for another rate" } }
                    input #rate type="number" name="rate" min="0" max="100" step="0.1" inputmode="decimal";
                }
                div {
                    label for="reason" { "Reason " span.hint { "for another rate" } }
                    textarea #reason name="reason" rows="2" maxlength="1000" {}
                }
                button.primary type="submit" { "Record feedback" }
            }
        } @else {
            p.note { "Feedback is given with a clinician key." }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{recalibration_words, spread_words};

    #[test]
    fn the_spread_is_named_as_the_record_carries_it() {
        let whole = spread_words(
            Some(
                &serde_json::json!({"spread": "whole_fit_nested", "omega_per_sqrt_h": 0.0381, "covariance_scale": 1.0}),
            ),
            "10 pairs",
        );
        assert!(whole.contains("uncertainty of the whole fit") && whole.contains("100% of that"), "{whole}");
        assert!(whole.contains("0.0381 per") && whole.ends_with("learned from 10 pairs."), "{whole}");
        // Records made before the field existed were beta-only.
        let old = spread_words(Some(&serde_json::json!({"omega_per_sqrt_h": 0.0381, "se_scale": 0.1151})), "10 pairs");
        assert!(old.contains("over insulin sensitivity") && old.contains("12% of the fit's"), "{old}");
        let beta = spread_words(Some(&serde_json::json!({"spread": "beta_only", "se_scale": 0.5})), "10 pairs");
        assert!(beta.contains("over insulin sensitivity"), "{beta}");
    }

    #[test]
    fn a_recalibration_is_named_with_what_it_was_learned_on() {
        assert_eq!(recalibration_words(None), "");
        assert_eq!(recalibration_words(Some(&serde_json::json!({}))), "");
        let words = recalibration_words(Some(&serde_json::json!({
            "below_80": {"intercept": -1.3, "slope": 0.66, "covariance": [0.02, 0.0, 0.002], "pairs": 55996, "events": 121}
        })));
        assert!(words.contains("below 80 mg/dL from 55996 pairs with 121 such readings"), "{words}");
        assert!(!words.contains("below 70"), "{words}");
    }
}
