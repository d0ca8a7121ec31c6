//! The schema migrations of both stores, embedded in the binary.
//!
//! Built at start from the files (`include_str!`) instead of by sqlx's `migrate!` macro:
//! the macro's crate compiles sqlx a second time for the compiler (the Postgres and SQLite
//! drivers, SQLite's C source included), a large part of a first build. The migrations
//! are the same values the macro makes (version and description from the file name,
//! sqlx's checksum of the text, `-- no-transaction` honoured), so databases migrated by
//! either run on; a test holds both lists to what sqlx reads from the folders.

use sqlx::migrate::{Migration, MigrationType, Migrator};
use sqlx::SqlStr;
use std::borrow::Cow;

/// A migration file: its name and text.
type File = (&'static str, &'static str);

macro_rules! files {
    ($dir:literal: $($name:literal),* $(,)?) => {
        &[$(($name, include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/", $dir, "/", $name)))),*]
    };
}

/// `migrations/`: PostgreSQL + PostGIS.
pub const POSTGIS: &[File] = files!("migrations":
    "0001_init.sql",
    "0002_merge_index.sql",
    "0003_defect_accumulator.sql",
    "0004_module_layout.sql",
    "0005_accumulator_bytes.sql",
    "0006_serving.sql",
    "0007_sort_indexes.sql",
    "0008_defect_id_scheme.sql",
    "0009_evidence.sql",
    "0010_statistical_split.sql",
    "0011_neighbour_search.sql",
    "0012_centroid_statistics.sql",
    "0013_capture_conditions.sql",
    "0014_inspections.sql",
    "0015_electrical_hierarchy.sql",
    "0016_webhooks.sql",
    "0017_site_inverters.sql",
    "0018_webhook_disabled_event.sql",
    "0019_observation_tiles.sql",
    "0020_defect_counts.sql",
    "0021_absorbed_hosts.sql",
    "0022_split_reports.sql",
);

/// `migrations-sqlite/`: the embedded SQLite store.
pub const SQLITE: &[File] = files!("migrations-sqlite":
    "0001_init.sql",
    "0002_defect_id_scheme.sql",
    "0003_evidence.sql",
    "0004_statistical_split.sql",
    "0005_neighbour_search.sql",
    "0006_capture_conditions.sql",
    "0007_inspections.sql",
    "0008_electrical_hierarchy.sql",
    "0009_webhooks.sql",
    "0010_site_inverters.sql",
    "0011_webhook_disabled_event.sql",
    "0012_defect_counts.sql",
    "0013_absorbed_hosts.sql",
    "0014_split_reports.sql",
);

/// The migrator of these files, as sqlx would read them from their folder.
pub fn migrator(files: &'static [File]) -> Migrator {
    Migrator::with_migrations(
        files
            .iter()
            .map(|&(name, sql)| {
                let (version, rest) = name
                    .split_once('_')
                    .expect("a migration file is named VERSION_DESCRIPTION.sql");
                let version: i64 = version.parse().expect("a migration's version is a number");
                let description = rest.trim_end_matches(".sql").replace('_', " ");
                Migration::new(
                    version,
                    Cow::Owned(description),
                    MigrationType::Simple,
                    SqlStr::from_static(sql),
                    sql.starts_with("-- no-transaction"),
                )
            })
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    /// A migrator's migrations as (version, description, checksum, no_tx).
    fn listed(m: &Migrator) -> Vec<(i64, String, Vec<u8>, bool)> {
        m.iter()
            .map(|m| {
                (
                    m.version,
                    m.description.to_string(),
                    m.checksum.to_vec(),
                    m.no_tx,
                )
            })
            .collect()
    }

    /// What sqlx itself reads from a folder.
    async fn from_folder(dir: &str) -> Vec<(i64, String, Vec<u8>, bool)> {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(dir);
        listed(&Migrator::new(path.as_path()).await.unwrap())
    }

    fn embedded(files: &'static [File]) -> Vec<(i64, String, Vec<u8>, bool)> {
        listed(&migrator(files))
    }

    #[tokio::test]
    async fn the_embedded_migrations_are_the_folders_every_file_with_sqlxs_checksum() {
        // A file added to a folder but not listed here fails this, as does any difference
        // in version, description or checksum (which would refuse to start on a database
        // migrated before).
        assert_eq!(embedded(POSTGIS), from_folder("migrations").await);
        assert_eq!(embedded(SQLITE), from_folder("migrations-sqlite").await);
        assert_eq!(embedded(POSTGIS).len(), 22);
    }
}
