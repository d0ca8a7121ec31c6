-- The defect list's sort orders, each an index in exactly the ORDER BY's expressions, so a
-- page (and a cursor's next page) is an index range, not a sort of the whole site: at
-- 100,000 defects a sort by temperature took ~140 ms and one by severity ~500 ms
-- (docs/BENCHMARKS.md). `last_seen` already has defects_live; `id` has the primary key.
-- Each costs ingest one index entry per defect row written (measured in docs/BENCHMARKS.md).
CREATE INDEX defects_by_first_seen ON defects (site_id, first_seen, defect_id)
    WHERE merged_into IS NULL;
CREATE INDEX defects_by_temp ON defects (site_id, (COALESCE(temp_peak_c, -1e300)), defect_id)
    WHERE merged_into IS NULL;
CREATE INDEX defects_by_delta_t ON defects (site_id, (COALESCE(delta_t_k, -1e300)), defect_id)
    WHERE merged_into IS NULL;
CREATE INDEX defects_by_conf ON defects (site_id, conf_max, defect_id)
    WHERE merged_into IS NULL;
CREATE INDEX defects_by_severity ON defects (site_id, (coa::float8), last_seen, defect_id)
    WHERE merged_into IS NULL;
