//! `GET /api/v1/sites/{site_id}/map.svg`: a picture of the site's defects (and its module
//! layout, when it has one) coloured by class of abnormality, with a legend, a scale bar
//! and a north arrow. The list's filters choose the defects; the frame is the site's
//! whole extent (modules, boundary and defects) unless `bbox` zooms in, so maps of one site
//! with different filters line up. Streamed like the exports: memory stays flat.

use super::error::ApiError;
use super::export::ROWS_IN_FLIGHT;
use super::export::{send, send_if_full, streamed_body, Chunk, StreamError};
use crate::state::AppState;
use crate::store::SortKey;
use crate::store::Store;
use axum::extract::{Path, RawQuery, State};
use axum::http::{header, HeaderMap};
use axum::response::{IntoResponse, Response};
use pvfleet_core::export::svg::{MapBounds, SvgMapWriter};

async fn produce(
    state: AppState,
    site_id: String,
    q: crate::store::DefectQuery,
    filtered: bool,
    bounds: Option<MapBounds>,
    tx: tokio::sync::mpsc::Sender<Chunk>,
) -> Result<(), StreamError> {
    let subtitle = format!(
        "{} · made {} · WGS84, north up",
        if filtered {
            "defects matching the filters"
        } else {
            "every live defect"
        },
        chrono::Utc::now().format("%Y-%m-%d %H:%M UTC"),
    );
    let mut map = SvgMapWriter::new(
        Vec::new(),
        &format!("{site_id}: defects by class of abnormality"),
        &subtitle,
        bounds,
    )?;
    if let Some(b) = bounds {
        let (modules_tx, modules) = tokio::sync::mpsc::channel(ROWS_IN_FLIGHT);
        let reader = state.store.stream_modules(&site_id, b, modules_tx);
        let writer = async {
            let mut modules = modules;
            while let Some(ring) = modules.recv().await {
                map.write_module(&ring)?;
                send_if_full(map.get_mut(), &tx).await?;
            }
            Ok::<_, StreamError>(())
        };
        let (read, written) = tokio::join!(reader, writer);
        written?;
        read?;
    }
    let (rows_tx, rows) = tokio::sync::mpsc::channel(ROWS_IN_FLIGHT);
    let reader = state.store.stream_defects(&site_id, &q, rows_tx);
    let writer = async {
        // Owned here: when writing fails the receiver goes, and the reader stops.
        let mut rows = rows;
        while let Some(d) = rows.recv().await {
            map.write_defect(&d)?;
            send_if_full(map.get_mut(), &tx).await?;
        }
        Ok::<_, StreamError>(())
    };
    let (read, written) = tokio::join!(reader, writer);
    written?;
    read?;
    let (rest, _) = map.finish()?;
    send(rest, &tx).await
}

/// A map of what became of each defect between two inspections (the comparison's
/// defects coloured by change over the site's layout), as one SVG document.
pub async fn comparison_svg(
    state: &AppState,
    site_id: &str,
    c: &crate::inspection::Comparison,
) -> Result<String, String> {
    use pvfleet_core::export::svg::MapKey;
    let changes: std::collections::HashMap<&str, &str> = c
        .defects
        .iter()
        .map(|d| (d.defect_id.as_str(), d.change))
        .collect();
    // The compared defects, read by each inspection (a defect either saw).
    let mut defects: Vec<pvfleet_core::merge::DefectSummary> = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for inspection in [&c.a, &c.b] {
        let q = crate::store::DefectQuery {
            inspection: Some(inspection.clone()),
            limit: None,
            ..Default::default()
        };
        let got = crate::store::collected(|tx| state.store.stream_defects(site_id, &q, tx))
            .await
            .map_err(|e| e.to_string())?;
        for mut d in got {
            if let Some(change) = changes.get(d.id.as_str()) {
                if seen.insert(d.id.clone()) {
                    d.attributes
                        .insert("change".into(), serde_json::json!(change));
                    defects.push(d);
                }
            }
        }
    }
    // What needs a crew on top: not covered and resolved first, new and worsened last.
    let rank = |d: &pvfleet_core::merge::DefectSummary| match d.attributes["change"].as_str() {
        Some("not_covered") => 0,
        Some("resolved") => 1,
        Some("improved") => 2,
        Some("persisting") => 3,
        Some("new") => 4,
        _ => 5,
    };
    defects.sort_by_key(|d| (rank(d), d.id.clone()));
    drawn_svg(
        state,
        site_id,
        &format!("{site_id}: {} → {}, what became of each defect", c.a, c.b),
        &format!(
            "ΔT step {} K · made {} · WGS84, north up",
            c.step_k,
            chrono::Utc::now().format("%Y-%m-%d %H:%M UTC")
        ),
        MapKey::Change,
        &defects,
    )
    .await
}

/// The defects an inspection saw, each coloured by the CoA of **that inspection's** own
/// sightings (`grades`, by defect id; as its report's tables grade them), CoA 3 on top.
pub async fn inspection_svg(
    state: &AppState,
    site_id: &str,
    inspection_id: &str,
    grades: &std::collections::HashMap<String, pvfleet_core::taxonomy::ClassOfAbnormality>,
) -> Result<String, String> {
    use pvfleet_core::export::svg::MapKey;
    let q = crate::store::DefectQuery {
        inspection: Some(inspection_id.to_string()),
        limit: None,
        ..Default::default()
    };
    let mut defects = crate::store::collected(|tx| state.store.stream_defects(site_id, &q, tx))
        .await
        .map_err(|e| e.to_string())?;
    for d in &mut defects {
        if let Some(&coa) = grades.get(&d.id) {
            d.coa = coa;
        }
    }
    defects.sort_by_key(|d| (d.coa.number(), d.id.clone()));
    drawn_svg(
        state,
        site_id,
        &format!("{site_id}: inspection {inspection_id}, defects by class of abnormality"),
        &format!(
            "CoA from this inspection's sightings · made {} · WGS84, north up",
            chrono::Utc::now().format("%Y-%m-%d %H:%M UTC")
        ),
        MapKey::Coa,
        &defects,
    )
    .await
}

/// `defects`, in their order, over the site's layout and whole extent, keyed by `key`.
async fn drawn_svg(
    state: &AppState,
    site_id: &str,
    title: &str,
    subtitle: &str,
    key: pvfleet_core::export::svg::MapKey,
    defects: &[pvfleet_core::merge::DefectSummary],
) -> Result<String, String> {
    let bounds = state
        .store
        .site_extent(site_id)
        .await
        .map_err(|e| e.to_string())?;
    let mut map =
        SvgMapWriter::keyed(Vec::new(), title, subtitle, bounds, key).map_err(|e| e.to_string())?;
    if let Some(b) = bounds {
        let rings = crate::store::collected(|tx| state.store.stream_modules(site_id, b, tx))
            .await
            .map_err(|e| e.to_string())?;
        for r in &rings {
            map.write_module(r).map_err(|e| e.to_string())?;
        }
    }
    for d in defects {
        map.write_defect(d).map_err(|e| e.to_string())?;
    }
    let (out, _) = map.finish().map_err(|e| e.to_string())?;
    String::from_utf8(out).map_err(|e| format!("not UTF-8: {e}"))
}

/// `GET /api/v1/sites/{site_id}/map.svg`.
#[utoipa::path(
    get,
    path = "/api/v1/sites/{site_id}/map.svg",
    tag = "exports",
    summary = "An SVG map of the site's defects by severity, with legend, scale bar and north arrow",
    description = "Defects are drawn by their polygon (or a dot when too small to see) in the colour of their class of abnormality, CoA 3 on top; the site's module layout, when imported, in grey. The frame is the site's extent, or `bbox`.",
    params(("site_id" = String, Path, description = "The site"),
        super::schema::DefectFilters, super::schema::QueryToken),
    responses(
        (status = 200, description = "The map", body = String, content_type = "image/svg+xml"),
        (status = 401, description = "No, unknown, revoked or expired token", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 403, description = "The token may not do this", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such resource", body = super::schema::Problem, content_type = "application/problem+json"),
        (status = 422, description = "Bad fields, each named by pointer", body = super::schema::Problem, content_type = "application/problem+json")
    ),
    security(("bearer" = []), ("access_token" = []))
)]
pub async fn map_svg(
    State(state): State<AppState>,
    headers: HeaderMap,
    Path(site_id): Path<String>,
    RawQuery(raw): RawQuery,
) -> Result<Response, ApiError> {
    let (auth, mut q, tag) =
        super::export::authorised_filters(&state, &headers, &site_id, raw.as_deref(), "map")
            .await?;
    if let Some(r) = super::cache::unchanged(&headers, &tag) {
        return Ok(r);
    }
    let bounds = match q.bbox {
        // A box across the antimeridian is drawn as the site's extent.
        Some([w, s, e, n]) if w <= e => Some(MapBounds {
            min_lat: s,
            min_lon: w,
            max_lat: n,
            max_lon: e,
        }),
        _ => state.store.site_extent(&site_id).await?,
    };
    // Least severe first, so CoA 3 is drawn on top.
    q.sort = SortKey::Severity;
    q.desc = false;
    let filtered = auth.rest.as_deref().is_some_and(|r| !r.is_empty());
    let body = streamed_body("map", site_id.clone(), |tx| {
        produce(state.clone(), site_id.clone(), q, filtered, bounds, tx)
    });
    Ok((
        [
            (
                header::CONTENT_TYPE,
                axum::http::HeaderValue::from_static("image/svg+xml"),
            ),
            (
                header::CACHE_CONTROL,
                axum::http::HeaderValue::from_static(super::cache::REVALIDATE),
            ),
            (header::ETAG, tag.header()),
        ],
        body,
    )
        .into_response())
}
