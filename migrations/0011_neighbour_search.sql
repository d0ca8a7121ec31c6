-- The neighbour search moves out of process memory (docs/ARCHITECTURE.md, "Consolidation
-- working set"): a replica reads the sightings near a new report from the observations'
-- centroid index (0001) and the coverage near a defect from this one.
CREATE INDEX report_coverage_box ON report_coverage
    USING gist (box(point(min_lon, min_lat), point(max_lon, max_lat)));
