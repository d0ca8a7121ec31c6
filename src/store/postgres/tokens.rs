//! PostGIS: API tokens (stored as hashes).

use super::*;

/// Stores a new token's hash and rights.
pub(super) async fn insert_token(store: &PgStore, t: &TokenRow<'_>) -> Result<(), StoreError> {
    for s in t.site_ids {
        if store.site(s).await?.is_none() {
            return Err(StoreError::NotFound(format!("site {s} does not exist")));
        }
    }
    sqlx::query(
        "INSERT INTO tokens (token_id, secret_hash, role, uav_id, site_ids, label, expires_at)
         VALUES ($1, $2, $3, $4, $5, $6, $7)",
    )
    .bind(t.token_id)
    .bind(t.secret_hash)
    .bind(t.role.as_str())
    .bind(t.uav_id)
    .bind(t.site_ids)
    .bind(t.label)
    .bind(t.expires_at)
    .execute(&store.pool)
    .await
    .doing("storing a token")?;
    Ok(())
}

/// The principal a presented token stands for; `None` when it is unknown, wrong,
/// revoked or expired (the caller cannot tell which, on purpose).
pub(super) async fn authenticate(
    store: &PgStore,
    token: &str,
) -> Result<Option<Principal>, StoreError> {
    let Some((id, secret)) = crate::auth::split(token) else {
        return Ok(None);
    };
    let row = sqlx::query(
        "SELECT secret_hash, role, uav_id, site_ids, revoked_at IS NULL AND (expires_at IS NULL OR expires_at > now())
         FROM tokens WHERE token_id = $1",
    )
    .bind(id)
    .fetch_optional(&store.pool)
    .await
    .doing("checking a token")?;
    Ok(super::principal_of(
        id,
        secret,
        row.map(|r| super::StoredToken {
            secret_hash: r.get(0),
            role: r.get(1),
            uav_id: r.get(2),
            site_ids: r.get(3),
            live: r.get(4),
        }),
    ))
}

/// Every token, newest first.
pub(super) async fn list_tokens(store: &PgStore) -> Result<Vec<TokenInfo>, StoreError> {
    let rows = sqlx::query(
        "SELECT token_id, role, uav_id, site_ids, label, created_at, expires_at, revoked_at
         FROM tokens ORDER BY created_at DESC, token_id",
    )
    .fetch_all(&store.pool)
    .await
    .doing("listing tokens")?;
    Ok(rows
        .into_iter()
        .filter_map(|r| {
            let role: String = r.get(1);
            Some(TokenInfo {
                token_id: r.get(0),
                role: Role::parse(&role)?,
                uav_id: r.get(2),
                site_ids: r.get(3),
                label: r.get(4),
                created_at: r.get(5),
                expires_at: r.get(6),
                revoked_at: r.get(7),
            })
        })
        .collect())
}

/// Revokes a token; an unknown id is an error.
pub(super) async fn revoke_token(store: &PgStore, token_id: &str) -> Result<(), StoreError> {
    let r = sqlx::query(
        "UPDATE tokens SET revoked_at = COALESCE(revoked_at, now()) WHERE token_id = $1",
    )
    .bind(token_id)
    .execute(&store.pool)
    .await
    .doing("revoking a token")?;
    if r.rows_affected() == 0 {
        return Err(StoreError::NotFound(format!("no token {token_id}")));
    }
    Ok(())
}

pub(super) async fn has_tokens(store: &PgStore) -> Result<bool, StoreError> {
    sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM tokens)")
        .fetch_one(&store.pool)
        .await
        .doing("looking for tokens")
}
