-- Every inverter of a site's layout, in name order (docs/SCADA.md): the per-inverter
-- rollups list each one, those without open defects too, and the Modbus map serves them
-- in this order. Written by each layout import; derived here for layouts stored before.
ALTER TABLE sites ADD COLUMN inverters TEXT NOT NULL DEFAULT '[]';
UPDATE sites SET inverters = COALESCE(
    (SELECT json_group_array(inverter) FROM
        (SELECT DISTINCT inverter FROM site_modules m
         WHERE m.site_id = sites.site_id AND m.inverter IS NOT NULL ORDER BY inverter)),
    '[]');
