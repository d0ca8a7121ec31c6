//! Exports of a site's defects: GeoJSON (RFC 7946), KML 2.2 and CSV, with the list's
//! filters, streamed from the database in constant memory: rows are written one at a time
//! into a small buffer that is handed to the response body whenever it passes 64 KiB. A
//! database failure mid-stream aborts the body (the client sees a truncated transfer, never
//! a silently short but well-formed file).

use super::error::ApiError;
use super::{principal_or_query_token, Reader};
use crate::state::AppState;
use crate::store::defects::{summary_from_row, summary_query, DefectQuery};
use crate::store::{Doing, StoreError};
use axum::body::Body;
use axum::extract::{Path, RawQuery, State};
use axum::http::{header, HeaderMap};
use axum::response::{IntoResponse, Response};
use bytes::Bytes;
use pvfleet_core::export::csv::CsvWriter;
use pvfleet_core::export::geojson::GeoJsonWriter;
use pvfleet_core::export::kml::KmlDocWriter;
use pvfleet_core::merge::DefectSummary;
use std::io;

/// Bytes buffered before they go to the client.
const CHUNK: usize = 64 * 1024;

/// An export format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// RFC 7946 FeatureCollection.
    GeoJson,
    /// KML 2.2 document.
    Kml,
    /// RFC 4180 CSV.
    Csv,
}

impl Format {
    fn content_type(self) -> &'static str {
        match self {
            Format::GeoJson => "application/geo+json",
            Format::Kml => "application/vnd.google-earth.kml+xml",
            Format::Csv => "text/csv; charset=utf-8; header=present",
        }
    }

    fn extension(self) -> &'static str {
        match self {
            Format::GeoJson => "geojson",
            Format::Kml => "kml",
            Format::Csv => "csv",
        }
    }
}

enum Sink {
    GeoJson(GeoJsonWriter<Vec<u8>>),
    Kml(KmlDocWriter<Vec<u8>>),
    Csv(CsvWriter<Vec<u8>>),
}

#[derive(Debug, thiserror::Error)]
enum ExportError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error("writing the export: {0}")]
    Write(String),
    #[error("the client went away")]
    Closed,
}

impl Sink {
    fn new(format: Format, name: &str) -> Result<Sink, ExportError> {
        let w = |e: &dyn std::fmt::Display| ExportError::Write(e.to_string());
        Ok(match format {
            Format::GeoJson => Sink::GeoJson(GeoJsonWriter::new(Vec::new()).map_err(|e| w(&e))?),
            Format::Kml => Sink::Kml(KmlDocWriter::new(Vec::new(), name).map_err(|e| w(&e))?),
            Format::Csv => Sink::Csv(CsvWriter::new(Vec::new()).map_err(|e| w(&e))?),
        })
    }

    fn write(&mut self, d: &DefectSummary) -> Result<(), ExportError> {
        let r = match self {
            Sink::GeoJson(x) => x.write(d).map_err(|e| e.to_string()),
            Sink::Kml(x) => x.write(d).map_err(|e| e.to_string()),
            Sink::Csv(x) => x.write(d).map_err(|e| e.to_string()),
        };
        r.map_err(ExportError::Write)
    }

    fn buffer(&mut self) -> &mut Vec<u8> {
        match self {
            Sink::GeoJson(x) => x.get_mut(),
            Sink::Kml(x) => x.get_mut(),
            Sink::Csv(x) => x.get_mut(),
        }
    }

    fn finish(self) -> Result<Vec<u8>, ExportError> {
        let r = match self {
            Sink::GeoJson(x) => x.finish().map(|o| o.0).map_err(|e| e.to_string()),
            Sink::Kml(x) => x.finish().map(|o| o.0).map_err(|e| e.to_string()),
            Sink::Csv(x) => x.finish().map(|o| o.0).map_err(|e| e.to_string()),
        };
        r.map_err(ExportError::Write)
    }
}

type Chunk = Result<Bytes, io::Error>;

async fn produce(
    state: AppState,
    site_id: String,
    q: DefectQuery,
    format: Format,
    tx: tokio::sync::mpsc::Sender<Chunk>,
) -> Result<(), ExportError> {
    use futures_util::TryStreamExt;
    let mut sink = Sink::new(format, &format!("{site_id} defects"))?;
    let mut query = summary_query(&site_id, &q);
    let mut rows = query.build().fetch(state.store.pool());
    while let Some(row) = rows.try_next().await.doing("reading defects to export")? {
        sink.write(&summary_from_row(&row))?;
        if sink.buffer().len() >= CHUNK {
            let bytes = std::mem::take(sink.buffer());
            tx.send(Ok(Bytes::from(bytes)))
                .await
                .map_err(|_| ExportError::Closed)?;
        }
    }
    let rest = sink.finish()?;
    tx.send(Ok(Bytes::from(rest)))
        .await
        .map_err(|_| ExportError::Closed)
}

/// Streams the site's defects matching the query in `format`.
pub async fn export(
    state: &AppState,
    headers: &HeaderMap,
    site_id: String,
    raw: Option<String>,
    format: Format,
) -> Result<Response, ApiError> {
    let (p, rest) = principal_or_query_token(state, headers, raw.as_deref()).await?;
    Reader::Dashboard.check(&p, &site_id)?;
    let q =
        super::defects::parse_query(rest.as_deref(), false).map_err(ApiError::InvalidRequest)?;
    super::sites::require_site(state, &site_id).await?;
    let (tx, rx) = tokio::sync::mpsc::channel::<Chunk>(4);
    let task_state = state.clone();
    let site = site_id.clone();
    tokio::spawn(async move {
        let err_tx = tx.clone();
        if let Err(e) = produce(task_state, site.clone(), q, format, tx).await {
            if !matches!(e, ExportError::Closed) {
                tracing::error!(site = %site, error = %e, "export failed mid-stream");
                let _ = err_tx.send(Err(io::Error::other(e.to_string()))).await;
            }
        }
    });
    let body = Body::from_stream(futures_util::stream::unfold(rx, |mut rx| async move {
        rx.recv().await.map(|chunk| (chunk, rx))
    }));
    Ok((
        [
            (header::CONTENT_TYPE, format.content_type().to_string()),
            (
                header::CONTENT_DISPOSITION,
                format!(
                    "inline; filename=\"{}-defects.{}\"",
                    site_id.replace(
                        |c: char| !c.is_ascii_alphanumeric() && c != '-' && c != '_',
                        "_"
                    ),
                    format.extension()
                ),
            ),
        ],
        body,
    )
        .into_response())
}

/// `GET /api/v1/sites/{site_id}/defects.geojson`.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/defects.geojson",
    tag = "exports",
    summary = "The site's defects as RFC 7946 FeatureCollection, streamed",
    params(("site_id" = String, Path, description = "The site"),
        ("bbox" = Option<String>, Query, description = "min_lon,min_lat,max_lon,max_lat"),
        ("class" = Option<String>, Query, description = "Canonical classes, comma-separated"),
        ("severity" = Option<String>, Query, description = "none, thermal, safety (or 1, 2, 3), comma-separated"),
        ("status" = Option<String>, Query, description = "Statuses, comma-separated"),
        ("min_conf" = Option<f64>, Query, description = "Lowest conf_max, [0, 1]"),
        ("first_seen_after" = Option<String>, Query, description = "RFC 3339"),
        ("first_seen_before" = Option<String>, Query, description = "RFC 3339"),
        ("last_seen_after" = Option<String>, Query, description = "RFC 3339"),
        ("last_seen_before" = Option<String>, Query, description = "RFC 3339"),
        ("flight" = Option<String>, Query, description = "Seen on this flight"),
        ("uav" = Option<String>, Query, description = "Seen by this UAV"),
        ("access_token" = Option<String>, Query, description = "The token, when no Authorization header can be sent")),
    responses(
        (status = 200, description = "Every matching defect", body = Object, content_type = "application/geo+json"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::openapi::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::openapi::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::openapi::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::openapi::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []), ("access_token" = []))
)]
pub async fn geojson(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    export(&state, &headers, site_id, raw, Format::GeoJson).await
}

/// `GET /api/v1/sites/{site_id}/defects.kml`.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/defects.kml",
    tag = "exports",
    summary = "The site's defects as KML 2.2 document, styled by severity, streamed",
    params(("site_id" = String, Path, description = "The site"),
        ("bbox" = Option<String>, Query, description = "min_lon,min_lat,max_lon,max_lat"),
        ("class" = Option<String>, Query, description = "Canonical classes, comma-separated"),
        ("severity" = Option<String>, Query, description = "none, thermal, safety (or 1, 2, 3), comma-separated"),
        ("status" = Option<String>, Query, description = "Statuses, comma-separated"),
        ("min_conf" = Option<f64>, Query, description = "Lowest conf_max, [0, 1]"),
        ("first_seen_after" = Option<String>, Query, description = "RFC 3339"),
        ("first_seen_before" = Option<String>, Query, description = "RFC 3339"),
        ("last_seen_after" = Option<String>, Query, description = "RFC 3339"),
        ("last_seen_before" = Option<String>, Query, description = "RFC 3339"),
        ("flight" = Option<String>, Query, description = "Seen on this flight"),
        ("uav" = Option<String>, Query, description = "Seen by this UAV"),
        ("access_token" = Option<String>, Query, description = "The token, when no Authorization header can be sent")),
    responses(
        (status = 200, description = "Every matching defect", body = String, content_type = "application/vnd.google-earth.kml+xml"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::openapi::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::openapi::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::openapi::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::openapi::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []), ("access_token" = []))
)]
pub async fn kml(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    export(&state, &headers, site_id, raw, Format::Kml).await
}

/// `GET /api/v1/sites/{site_id}/defects.csv`.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/defects.csv",
    tag = "exports",
    summary = "The site's defects as CSV for spreadsheets, streamed",
    params(("site_id" = String, Path, description = "The site"),
        ("bbox" = Option<String>, Query, description = "min_lon,min_lat,max_lon,max_lat"),
        ("class" = Option<String>, Query, description = "Canonical classes, comma-separated"),
        ("severity" = Option<String>, Query, description = "none, thermal, safety (or 1, 2, 3), comma-separated"),
        ("status" = Option<String>, Query, description = "Statuses, comma-separated"),
        ("min_conf" = Option<f64>, Query, description = "Lowest conf_max, [0, 1]"),
        ("first_seen_after" = Option<String>, Query, description = "RFC 3339"),
        ("first_seen_before" = Option<String>, Query, description = "RFC 3339"),
        ("last_seen_after" = Option<String>, Query, description = "RFC 3339"),
        ("last_seen_before" = Option<String>, Query, description = "RFC 3339"),
        ("flight" = Option<String>, Query, description = "Seen on this flight"),
        ("uav" = Option<String>, Query, description = "Seen by this UAV"),
        ("access_token" = Option<String>, Query, description = "The token, when no Authorization header can be sent")),
    responses(
        (status = 200, description = "Every matching defect", body = String, content_type = "text/csv"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::openapi::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::openapi::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::openapi::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::openapi::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []), ("access_token" = []))
)]
pub async fn csv(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    export(&state, &headers, site_id, raw, Format::Csv).await
}
