//! SQLite: API tokens (stored as hashes).

use super::*;

pub(super) async fn insert_token(store: &SqliteStore, t: &TokenRow<'_>) -> Result<(), StoreError> {
    for s in t.site_ids {
        if store.site(s).await?.is_none() {
            return Err(StoreError::NotFound(format!("site {s} does not exist")));
        }
    }
    sqlx::query(
        "INSERT INTO tokens (token_id, secret_hash, role, uav_id, site_ids, label, expires_at, created_at)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
    )
    .bind(t.token_id)
    .bind(t.secret_hash)
    .bind(t.role.as_str())
    .bind(t.uav_id)
    .bind(json_list(t.site_ids))
    .bind(t.label)
    .bind(t.expires_at.map(us))
    .bind(now_us())
    .execute(&store.pool)
    .await
    .doing("storing a token")?;
    Ok(())
}

pub(super) async fn authenticate(
    store: &SqliteStore,
    token: &str,
) -> Result<Option<Principal>, StoreError> {
    let Some((id, secret)) = crate::auth::split(token) else {
        return Ok(None);
    };
    let row = sqlx::query(
        "SELECT secret_hash, role, uav_id, site_ids,
                revoked_at IS NULL AND (expires_at IS NULL OR expires_at > ?2)
         FROM tokens WHERE token_id = ?1",
    )
    .bind(id)
    .bind(now_us())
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
            site_ids: serde_json::from_str(&r.get::<String, _>(3)).unwrap_or_default(),
            live: r.get(4),
        }),
    ))
}

pub(super) async fn list_tokens(store: &SqliteStore) -> Result<Vec<TokenInfo>, StoreError> {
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
            let sites: String = r.get(3);
            Some(TokenInfo {
                token_id: r.get(0),
                role: Role::parse(&role)?,
                uav_id: r.get(2),
                site_ids: serde_json::from_str(&sites).unwrap_or_default(),
                label: r.get(4),
                created_at: time(r.get(5)),
                expires_at: r.get::<Option<i64>, _>(6).map(time),
                revoked_at: r.get::<Option<i64>, _>(7).map(time),
            })
        })
        .collect())
}

pub(super) async fn revoke_token(store: &SqliteStore, token_id: &str) -> Result<(), StoreError> {
    let r =
        sqlx::query("UPDATE tokens SET revoked_at = COALESCE(revoked_at, ?2) WHERE token_id = ?1")
            .bind(token_id)
            .bind(now_us())
            .execute(&store.pool)
            .await
            .doing("revoking a token")?;
    if r.rows_affected() == 0 {
        return Err(StoreError::NotFound(format!("no token {token_id}")));
    }
    Ok(())
}

pub(super) async fn has_tokens(store: &SqliteStore) -> Result<bool, StoreError> {
    sqlx::query_scalar("SELECT EXISTS (SELECT 1 FROM tokens)")
        .fetch_one(&store.pool)
        .await
        .doing("looking for tokens")
}
