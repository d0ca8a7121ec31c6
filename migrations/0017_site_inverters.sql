-- Every inverter of a site's layout, in name order (docs/SCADA.md): the per-inverter
-- rollups list each one, those without open defects too, and the Modbus map serves them
-- in this order. Written by each layout import; derived here for layouts stored before.
ALTER TABLE sites ADD COLUMN inverters jsonb NOT NULL DEFAULT '[]';
UPDATE sites s SET inverters = x.inverters
FROM (SELECT site_id, jsonb_agg(inverter ORDER BY inverter COLLATE "C") AS inverters
      FROM (SELECT DISTINCT site_id, inverter FROM site_modules WHERE inverter IS NOT NULL) m
      GROUP BY site_id) x
WHERE s.site_id = x.site_id;
