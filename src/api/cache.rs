//! Entity tags for a site's list, exports and map: a dashboard or GIS tool that asks again
//! with `If-None-Match` and nothing changed gets `304 Not Modified` from one small read of
//! the site's row, without the list or the export being made again.
//!
//! The tag is weak (`W/"…"`: the same defects, not the same bytes; a KMZ's zip entry times
//! differ) and hashes what is asked (the kind of answer and the query, the token left out)
//! with the site's version ([`crate::store::Store::site_version`]: reports consolidated,
//! journal events, layout, settings, thresholds, name), which moves whenever anything those
//! answers show can change.

use super::error::ApiError;
use crate::state::AppState;
use crate::store::Store;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};

/// A weak entity tag, as sent in `ETag`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Tag(String);

impl Tag {
    /// The header value.
    pub(crate) fn header(&self) -> HeaderValue {
        HeaderValue::from_str(&self.0).expect("a tag is hex in quotes")
    }
}

/// The tag of answer `what` (e.g. `kml`, `list`) to `query` (without the token) on the
/// site as it is now; 404 (`no site "…"`, as [`super::query::require_site`]) when the site
/// does not exist, so the tagged answers need no existence check of their own.
pub(crate) async fn site_tag(
    state: &AppState,
    site_id: &str,
    what: &str,
    query: Option<&str>,
) -> Result<Tag, ApiError> {
    let version = state
        .store
        .site_version(site_id)
        .await?
        .ok_or_else(|| ApiError::NotFound(format!("no site {site_id:?}")))?;
    Ok(tag_of(site_id, what, query, &version))
}

fn tag_of(site_id: &str, what: &str, query: Option<&str>, version: &str) -> Tag {
    let mut h = Sha256::new();
    for part in [site_id, what, query.unwrap_or(""), version] {
        h.update(part.as_bytes());
        h.update([0]);
    }
    let hex: String = h.finalize()[..12]
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    Tag(format!("W/\"{hex}\""))
}

/// Whether `If-None-Match` names `tag` (weak comparison, RFC 9110 §13.1.2; `*` matches).
pub(crate) fn matches(headers: &HeaderMap, tag: &Tag) -> bool {
    let opaque = |t: &str| t.trim().trim_start_matches("W/").to_string();
    let ours = opaque(&tag.0);
    headers
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|t| t.trim() == "*" || opaque(t) == ours)
}

/// `304 Not Modified` with the tag, when the client's copy is current.
pub(crate) fn unchanged(headers: &HeaderMap, tag: &Tag) -> Option<Response> {
    matches(headers, tag).then(|| {
        (
            StatusCode::NOT_MODIFIED,
            [
                (header::ETAG, tag.header()),
                (header::CACHE_CONTROL, HeaderValue::from_static(REVALIDATE)),
            ],
        )
            .into_response()
    })
}

/// The strong tag of one defect's answer (its JSON), for `If-Match` on a status change.
pub(crate) fn defect_tag(detail: &crate::store::DefectDetail) -> Tag {
    let bytes = serde_json::to_vec(detail).expect("a defect serialises");
    let hex: String = Sha256::digest(&bytes)[..12]
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect();
    Tag(format!("\"{hex}\""))
}

/// Whether `If-Match` (when sent) names `tag`, by strong comparison (RFC 9110 §13.1.1: a
/// weak tag never matches); `*` matches any existing defect.
pub(crate) fn if_match_holds(headers: &HeaderMap, tag: &Tag) -> bool {
    let mut sent = headers
        .get_all(header::IF_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .map(str::trim)
        .peekable();
    if sent.peek().is_none() {
        return true;
    }
    sent.any(|t| t == "*" || t == tag.0)
}

/// What these answers say to caches: keep them privately, but ask every time (with the tag).
pub(crate) const REVALIDATE: &str = "private, no-cache";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tags_follow_the_site_version_and_the_query_and_match_weakly() {
        let a = tag_of("S1", "kml", Some("severity=safety"), "3/7/0");
        assert_eq!(a, tag_of("S1", "kml", Some("severity=safety"), "3/7/0"));
        assert_ne!(a, tag_of("S1", "kml", Some("severity=safety"), "4/7/0"));
        assert_ne!(a, tag_of("S1", "kml", None, "3/7/0"));
        assert_ne!(a, tag_of("S1", "kmz", Some("severity=safety"), "3/7/0"));
        assert_ne!(a, tag_of("S2", "kml", Some("severity=safety"), "3/7/0"));
        assert!(a.0.starts_with("W/\"") && a.0.ends_with('"'));
        let h = |v: &str| {
            let mut m = HeaderMap::new();
            m.insert(header::IF_NONE_MATCH, v.parse().unwrap());
            m
        };
        assert!(matches(&h(&a.0), &a));
        assert!(
            matches(&h(a.0.trim_start_matches("W/")), &a),
            "weak comparison"
        );
        assert!(matches(&h(&format!("\"x\", {}", a.0)), &a));
        assert!(matches(&h("*"), &a));
        assert!(!matches(&h("\"other\""), &a));
        assert!(!matches(&HeaderMap::new(), &a));
    }
}
