-- Merges re-point earlier merges into the absorbed defect (`merged_into = from`): without an
-- index that was a scan of the site's defects per merge, which made ingest slow down as a
-- site's history grew (seen in the ingest benchmark).
CREATE INDEX defects_merged_into ON defects (site_id, merged_into) WHERE merged_into IS NOT NULL;
