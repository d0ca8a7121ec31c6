-- The sightings near a new report are read by tile (docs/ARCHITECTURE.md, "The
-- consolidation working set"): a coarse grid of 1e-4 degrees, keyed as
-- pvfleet_core::neighbourhood::tile_key computes it (the same IEEE double arithmetic), and
-- one btree lookup of a report's tiles instead of a GiST scan per probe (7,000–14,000 of
-- them for a 10,000-detection flight, about 2.5 s into 300,000 observations).
ALTER TABLE observations ADD COLUMN tile bigint GENERATED ALWAYS AS (
    floor(ST_Y(centroid::geometry) * 10000)::bigint * 4000000
    + floor(ST_X(centroid::geometry) * 10000)::bigint + 1800000
) STORED;
CREATE INDEX observations_tile ON observations (site_id, tile);
