//! Prometheus metrics: requests, latencies, refusals, recommendations by controller status,
//! guards and warnings. Labels carry methods, routes and codes, never patient data.

use prometheus_client::encoding::text::encode;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

type Labels = Vec<(&'static str, String)>;

/// The service's metrics.
#[derive(Debug)]
pub struct Metrics {
    registry: Registry,
    /// Requests by method, route template and status.
    pub requests: Family<Labels, Counter>,
    /// Latency by method and route template (s).
    pub latency: Family<Labels, Histogram, fn() -> Histogram>,
    /// Refused requests by problem code.
    pub refused: Family<Labels, Counter>,
    /// Recommendations made, by protocol and the controller's status or unavailable reason
    /// (`insulin_effect_not_identified` among them).
    pub recommendations: Family<Labels, Counter>,
    /// Guards that fired, by code.
    pub guards: Family<Labels, Counter>,
    /// Warnings given with recommendations, by code (`parameter_at_bound` among them).
    pub warnings: Family<Labels, Counter>,
}

fn latency_histogram() -> Histogram {
    Histogram::new(exponential_buckets(0.0001, 2.0, 16))
}

impl Default for Metrics {
    fn default() -> Self {
        let mut registry = Registry::with_prefix("glycemic_cds");
        let requests = Family::<Labels, Counter>::default();
        let latency = Family::<Labels, Histogram, fn() -> Histogram>::new_with_constructor(latency_histogram);
        let refused = Family::<Labels, Counter>::default();
        let recommendations = Family::<Labels, Counter>::default();
        let guards = Family::<Labels, Counter>::default();
        let warnings = Family::<Labels, Counter>::default();
        registry.register("http_requests", "HTTP requests by method, route and status", requests.clone());
        registry.register("http_request_duration_seconds", "HTTP request latency by method and route", latency.clone());
        registry.register(
            "refused_requests",
            "Refused requests by problem code (401 and 403 included)",
            refused.clone(),
        );
        registry.register(
            "recommendations",
            "Recommendations by protocol and the controller's status (lqg label)",
            recommendations.clone(),
        );
        registry.register("guards", "Controller guards that fired, by code", guards.clone());
        registry.register("recommendation_warnings", "Warnings given with recommendations, by code", warnings.clone());
        Metrics { registry, requests, latency, refused, recommendations, guards, warnings }
    }
}

impl Metrics {
    /// Counts a new recommendation: its status, guards and warnings.
    pub fn count_recommendation(&self, rec: &crate::wire::Recommendation) {
        for code in rec.guard_codes() {
            self.guards.get_or_create(&vec![("code", code.to_string())]).inc();
        }
        for w in &rec.warnings {
            self.warnings.get_or_create(&vec![("code", w.code.clone())]).inc();
        }
        self.recommendations
            .get_or_create(&vec![("protocol", rec.protocol.id.clone()), ("lqg", rec.controller_status().to_string())])
            .inc();
    }

    /// Prometheus text exposition.
    pub fn encode(&self) -> String {
        let mut out = String::new();
        // Writing to a String cannot fail.
        let _ = encode(&mut out, &self.registry);
        out
    }
}
