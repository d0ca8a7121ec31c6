-- Statistics on the centroid's latitude and longitude, the expressions the list's `bbox`
-- filter tests exactly (after the GiST index's box). Without them the planner guesses a box
-- holds almost nothing and sorts every defect in it (195 ms for a view of a 100,000-defect
-- site); with them it walks the sort index and stops at the page (0.3 ms). The console's
-- worklist asks with the map's view on every pan.
CREATE STATISTICS IF NOT EXISTS defects_centroid_lat ON (ST_Y(centroid::geometry)) FROM defects;
CREATE STATISTICS IF NOT EXISTS defects_centroid_lon ON (ST_X(centroid::geometry)) FROM defects;
ANALYZE defects;
