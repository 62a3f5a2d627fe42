//! HTTP client for Valhalla: built once per run and shared by all workers.
//!
//! Requests pass through a bounded pool (at most `concurrency` in flight, so
//! a small local server is not flooded), time out, and are retried with
//! exponential backoff on transport errors and 5xx; a 4xx is Valhalla saying
//! the request itself is wrong and is not retried. Every request is counted
//! so callers (and tests) can tell that a cached run sent none.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::Duration;

use serde::de::DeserializeOwned;
use serde_json::{json, Value};

use super::api::*;
use super::{polyline, ValhallaError};

#[derive(Clone, Debug)]
pub struct ClientOptions {
    pub timeout_s: f64,
    pub retries: u32,
    pub concurrency: usize,
    /// First backoff; doubles on each retry.
    pub backoff_ms: u64,
}

impl Default for ClientOptions {
    fn default() -> Self {
        ClientOptions { timeout_s: 30.0, retries: 3, concurrency: 4, backoff_ms: 200 }
    }
}

pub struct Client {
    base: String,
    http: reqwest::blocking::Client,
    opts: ClientOptions,
    in_flight: Mutex<usize>,
    slot_free: Condvar,
    requests: AtomicU64,
}

/// Largest batch of points sent to `/locate` and `/height` in one request.
pub const LOCATE_BATCH: usize = 20;
pub const HEIGHT_BATCH: usize = 2000;

impl Client {
    pub fn new(base_url: &str, opts: ClientOptions) -> Result<Client, ValhallaError> {
        let http = reqwest::blocking::Client::builder()
            .timeout(Duration::from_secs_f64(opts.timeout_s))
            .connect_timeout(Duration::from_secs_f64(opts.timeout_s.min(10.0)))
            .build()
            .map_err(|e| ValhallaError::Transport { endpoint: base_url.into(), message: e.to_string() })?;
        Ok(Client {
            base: base_url.trim_end_matches('/').to_string(),
            http,
            opts,
            in_flight: Mutex::new(0),
            slot_free: Condvar::new(),
            requests: AtomicU64::new(0),
        })
    }

    pub fn base_url(&self) -> &str {
        &self.base
    }

    /// Requests sent so far (retries included).
    pub fn requests(&self) -> u64 {
        self.requests.load(Ordering::Relaxed)
    }

    fn acquire(&self) {
        let mut n = self.in_flight.lock().unwrap_or_else(|e| e.into_inner());
        while *n >= self.opts.concurrency.max(1) {
            n = self.slot_free.wait(n).unwrap_or_else(|e| e.into_inner());
        }
        *n += 1;
    }

    fn release(&self) {
        let mut n = self.in_flight.lock().unwrap_or_else(|e| e.into_inner());
        *n -= 1;
        self.slot_free.notify_one();
    }

    /// POST `body` to `/endpoint` and parse the answer as `T`.
    pub fn post<T: DeserializeOwned>(&self, endpoint: &str, body: &Value) -> Result<T, ValhallaError> {
        let url = format!("{}/{}", self.base, endpoint);
        let mut attempt = 0;
        loop {
            self.acquire();
            self.requests.fetch_add(1, Ordering::Relaxed);
            let res = self.http.post(&url).json(body).send().and_then(|r| {
                let status = r.status();
                r.text().map(|t| (status, t))
            });
            self.release();
            let retryable_err = match res {
                Ok((status, text)) if status.is_success() => {
                    return serde_json::from_str(&text).map_err(|e| ValhallaError::BadResponse {
                        endpoint: endpoint.into(),
                        message: format!("{e} (response starts `{}`)", text.chars().take(120).collect::<String>()),
                    });
                }
                Ok((status, text)) if status.is_client_error() => {
                    let b: Option<ErrorBody> = serde_json::from_str(&text).ok();
                    return Err(ValhallaError::Api {
                        endpoint: endpoint.into(),
                        status: status.as_u16(),
                        code: b.as_ref().map(|b| b.error_code).unwrap_or(0),
                        message: b.map(|b| b.error).unwrap_or_else(|| text.chars().take(200).collect()),
                    });
                }
                Ok((status, text)) => format!("HTTP {status}: {}", text.chars().take(200).collect::<String>()),
                Err(e) => {
                    if e.is_timeout() {
                        format!("timed out after {} s", self.opts.timeout_s)
                    } else {
                        format!("request failed: {e}")
                    }
                }
            };
            if attempt >= self.opts.retries {
                return Err(ValhallaError::Transport {
                    endpoint: endpoint.into(),
                    message: format!("{retryable_err} (after {} attempts)", attempt + 1),
                });
            }
            std::thread::sleep(Duration::from_millis(self.opts.backoff_ms.saturating_mul(1 << attempt.min(10))));
            attempt += 1;
        }
    }

    pub fn status(&self) -> Result<StatusResponse, ValhallaError> {
        self.post("status", &json!({}))
    }

    /// Route an O-D pair by car; the shape as (lat, lon).
    pub fn route(&self, from: LatLon, to: LatLon) -> Result<Vec<(f64, f64)>, ValhallaError> {
        let body = json!({"locations": [from, to], "costing": "auto", "units": "km"});
        let r: RouteResponse = self.post("route", &body)?;
        route_points(&r)
    }

    /// Map-match a shape and get per-edge attributes.
    pub fn trace_attributes(&self, shape: &[(f64, f64)], shape_match: &str) -> Result<TraceResponse, ValhallaError> {
        let pts: Vec<LatLon> = shape.iter().map(|&(lat, lon)| LatLon { lat, lon }).collect();
        let body = json!({
            "shape": pts,
            "costing": "auto",
            "shape_match": shape_match,
            "units": "km",
            "filters": {"attributes": TRACE_ATTRIBUTES, "action": "include"},
        });
        self.post("trace_attributes", &body)
    }

    /// Verbose `/locate` for points, in batches; one result per point.
    pub fn locate(&self, points: &[(f64, f64)]) -> Result<Vec<LocateResult>, ValhallaError> {
        let mut out = Vec::with_capacity(points.len());
        for chunk in points.chunks(LOCATE_BATCH) {
            let locs: Vec<LatLon> = chunk.iter().map(|&(lat, lon)| LatLon { lat, lon }).collect();
            let r: Vec<LocateResult> = self.post("locate", &json!({"locations": locs, "costing": "auto", "verbose": true}))?;
            if r.len() != chunk.len() {
                return Err(ValhallaError::BadResponse {
                    endpoint: "locate".into(),
                    message: format!("{} results for {} locations", r.len(), chunk.len()),
                });
            }
            out.extend(r);
        }
        Ok(out)
    }

    /// Heights (m) of points, in batches; `None` where the DEM has no data.
    pub fn height(&self, points: &[(f64, f64)]) -> Result<Vec<Option<f64>>, ValhallaError> {
        let mut out = Vec::with_capacity(points.len());
        for chunk in points.chunks(HEIGHT_BATCH) {
            let shape: Vec<LatLon> = chunk.iter().map(|&(lat, lon)| LatLon { lat, lon }).collect();
            let r: HeightResponse = self.post("height", &json!({"shape": shape, "range": false, "height_precision": 1}))?;
            if r.height.len() != chunk.len() {
                return Err(ValhallaError::BadResponse {
                    endpoint: "height".into(),
                    message: format!("{} heights for {} points", r.height.len(), chunk.len()),
                });
            }
            out.extend(r.height);
        }
        Ok(out)
    }
}

/// The route's shape as (lat, lon): the legs' polylines joined (each leg
/// starts where the last one ended, so that point is not repeated).
pub fn route_points(r: &RouteResponse) -> Result<Vec<(f64, f64)>, ValhallaError> {
    let mut pts = Vec::new();
    for leg in &r.trip.legs {
        let mut p = polyline::decode(&leg.shape).map_err(|m| ValhallaError::BadResponse { endpoint: "route".into(), message: m })?;
        if !pts.is_empty() && !p.is_empty() {
            p.remove(0);
        }
        pts.extend(p);
    }
    if pts.len() < 2 {
        return Err(ValhallaError::BadResponse { endpoint: "route".into(), message: "route shape has < 2 points".into() });
    }
    Ok(pts)
}
