-- The electrical hierarchy; as migrations/0015_electrical_hierarchy.sql for PostGIS.
ALTER TABLE site_modules ADD COLUMN properties TEXT;
ALTER TABLE site_modules ADD COLUMN inverter TEXT;
ALTER TABLE site_modules ADD COLUMN combiner TEXT;
ALTER TABLE site_modules ADD COLUMN string_name TEXT;
ALTER TABLE site_modules ADD COLUMN table_name TEXT;
ALTER TABLE defects ADD COLUMN module_idx INTEGER;
UPDATE defects SET module_idx = (
    SELECT o.module_idx FROM observations o
    WHERE o.site_id = defects.site_id AND o.defect_id = defects.defect_id AND o.module_idx IS NOT NULL
    GROUP BY o.module_idx ORDER BY count(*) DESC, o.module_idx LIMIT 1);
