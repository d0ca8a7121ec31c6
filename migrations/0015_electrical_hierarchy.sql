-- The electrical hierarchy (docs/LAYOUT.md): each module's owner properties as imported,
-- and its inverter, combiner, string and table read from them by the import's field map;
-- each defect's module (the one its centroid lies on).
ALTER TABLE site_modules
    ADD COLUMN properties jsonb,
    ADD COLUMN inverter text,
    ADD COLUMN combiner text,
    ADD COLUMN string_name text,
    ADD COLUMN table_name text;
ALTER TABLE defects ADD COLUMN module_idx integer;
-- Defects stored before: the module most of their sightings lie on (an import or a
-- recluster sets the centroid's module).
UPDATE defects d SET module_idx = x.m
FROM (SELECT DISTINCT ON (site_id, defect_id) site_id, defect_id, module_idx AS m
      FROM observations WHERE module_idx IS NOT NULL
      GROUP BY site_id, defect_id, module_idx
      ORDER BY site_id, defect_id, count(*) DESC, module_idx) x
WHERE d.site_id = x.site_id AND d.defect_id = x.defect_id;
