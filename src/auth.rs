//! Bearer tokens and what each role may do.
//!
//! A token reads `pvf_<token_id>_<secret>`: the id (12 hex digits) finds the row, the
//! secret (32 random bytes, 64 hex digits) is checked against its stored SHA-256 in constant
//! time. The secret itself is never stored or logged.

use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

/// What a token may do.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, utoipa::ToSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Sends reports for one UAV on its sites.
    Ingest,
    /// Reads its sites.
    Viewer,
    /// Reads its sites and works on defects.
    Operator,
    /// Reads the alarm endpoints of its sites.
    Scada,
    /// Everything, on every site.
    Admin,
}

impl Role {
    /// The role's name as stored.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Ingest => "ingest",
            Role::Viewer => "viewer",
            Role::Operator => "operator",
            Role::Scada => "scada",
            Role::Admin => "admin",
        }
    }

    /// Parses a stored or typed role name.
    pub fn parse(s: &str) -> Option<Role> {
        Some(match s {
            "ingest" => Role::Ingest,
            "viewer" => Role::Viewer,
            "operator" => Role::Operator,
            "scada" => Role::Scada,
            "admin" => Role::Admin,
            _ => return None,
        })
    }
}

/// An authenticated caller.
#[derive(Debug, Clone, PartialEq)]
pub struct Principal {
    /// The token's public id.
    pub token_id: String,
    /// Its role.
    pub role: Role,
    /// The UAV an ingest token is bound to.
    pub uav_id: Option<String>,
    /// The sites it is bound to (unused for admin).
    pub site_ids: Vec<String>,
}

impl Principal {
    /// Whether the principal may act on `site`.
    pub fn allows_site(&self, site: &str) -> bool {
        self.role == Role::Admin || self.site_ids.iter().any(|s| s == site)
    }

    /// Whether the principal may send reports for `uav` on `site`.
    pub fn may_ingest(&self, site: &str, uav: &str) -> bool {
        match self.role {
            Role::Admin => true,
            Role::Ingest => self.uav_id.as_deref() == Some(uav) && self.allows_site(site),
            _ => false,
        }
    }
}

/// A freshly made token: the full secret string is shown once and never again.
pub struct NewToken {
    /// The public id.
    pub token_id: String,
    /// SHA-256 of the secret, to store.
    pub secret_hash: Vec<u8>,
    /// `pvf_<id>_<secret>`, for the user.
    pub token: String,
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Makes a token from the operating system's random source.
pub fn generate() -> Result<NewToken, getrandom::Error> {
    let mut id = [0u8; 6];
    let mut secret = [0u8; 32];
    getrandom::fill(&mut id)?;
    getrandom::fill(&mut secret)?;
    let (token_id, secret) = (hex(&id), hex(&secret));
    Ok(NewToken {
        secret_hash: hash_secret(&secret),
        token: format!("pvf_{token_id}_{secret}"),
        token_id,
    })
}

/// SHA-256 of a token secret.
pub fn hash_secret(secret: &str) -> Vec<u8> {
    Sha256::digest(secret.as_bytes()).to_vec()
}

/// The token of an `Authorization` header value with the Bearer scheme (the scheme name
/// is case-insensitive, RFC 9110 §11.1), trimmed; `None` for another scheme or none.
pub fn bearer(authorization: &str) -> Option<&str> {
    let (scheme, token) = authorization.trim_start().split_once(' ')?;
    let token = token.trim();
    (scheme.eq_ignore_ascii_case("bearer") && !token.is_empty()).then_some(token)
}

/// Splits `pvf_<id>_<secret>` into id and secret; `None` when it is not of that form.
pub fn split(token: &str) -> Option<(&str, &str)> {
    let rest = token.strip_prefix("pvf_")?;
    let (id, secret) = rest.split_once('_')?;
    let ok = id.len() == 12
        && secret.len() == 64
        && id
            .bytes()
            .chain(secret.bytes())
            .all(|b| b.is_ascii_hexdigit());
    ok.then_some((id, secret))
}

/// Whether `secret` hashes to `stored`, compared in constant time.
pub fn secret_matches(secret: &str, stored: &[u8]) -> bool {
    let h = hash_secret(secret);
    h.len() == stored.len() && bool::from(h.ct_eq(stored))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generated_tokens_split_and_verify() {
        let t = generate().unwrap();
        let (id, secret) = split(&t.token).unwrap();
        assert_eq!(id, t.token_id);
        assert!(secret_matches(secret, &t.secret_hash));
        let mut wrong = secret.to_string();
        wrong.replace_range(0..1, if wrong.starts_with('0') { "1" } else { "0" });
        assert!(!secret_matches(&wrong, &t.secret_hash));
        assert_ne!(generate().unwrap().token, t.token);
    }

    #[test]
    fn malformed_tokens_do_not_split() {
        assert!(split("pvf_abc").is_none());
        assert!(split("Bearer x").is_none());
        assert_eq!(bearer("Bearer pvf_x"), Some("pvf_x"));
        assert_eq!(bearer("bearer  pvf_x "), Some("pvf_x"));
        assert_eq!(bearer("BEARER pvf_x"), Some("pvf_x"));
        assert_eq!(bearer("Basic dXNlcjpwYXNz"), None);
        assert_eq!(bearer("Bearer "), None);
        assert_eq!(bearer("Bearerpvf_x"), None);
        assert!(split(&format!("pvf_{}_{}", "z".repeat(12), "0".repeat(64))).is_none());
    }

    #[test]
    fn ingest_rights_are_bound_to_uav_and_site() {
        let p = Principal {
            token_id: "t".into(),
            role: Role::Ingest,
            uav_id: Some("U1".into()),
            site_ids: vec!["S1".into()],
        };
        assert!(p.may_ingest("S1", "U1"));
        assert!(!p.may_ingest("S1", "U2"));
        assert!(!p.may_ingest("S2", "U1"));
        let v = Principal {
            role: Role::Viewer,
            uav_id: None,
            ..p.clone()
        };
        assert!(!v.may_ingest("S1", "U1"));
        assert!(v.allows_site("S1"));
    }
}
