-- The neighbour search out of process memory, as migrations/0011_neighbour_search.sql for
-- PostGIS: sightings near a report by a latitude range, coverage near a defect by R*Tree.
CREATE INDEX observations_lat ON observations (site_id, lat);

CREATE VIRTUAL TABLE report_coverage_box USING rtree(id, min_lat, max_lat, min_lon, max_lon);
INSERT INTO report_coverage_box (id, min_lat, max_lat, min_lon, max_lon)
    SELECT rowid, min_lat, max_lat, min_lon, max_lon FROM report_coverage;
CREATE TRIGGER report_coverage_box_insert AFTER INSERT ON report_coverage BEGIN
    INSERT OR REPLACE INTO report_coverage_box (id, min_lat, max_lat, min_lon, max_lon)
        VALUES (new.rowid, new.min_lat, new.max_lat, new.min_lon, new.max_lon);
END;
CREATE TRIGGER report_coverage_box_delete AFTER DELETE ON report_coverage BEGIN
    DELETE FROM report_coverage_box WHERE id = old.rowid;
END;
