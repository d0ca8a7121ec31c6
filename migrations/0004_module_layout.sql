-- A site's module layout and module-aware consolidation (docs/EVALUATION.md).
ALTER TABLE sites ADD COLUMN consolidation text NOT NULL DEFAULT 'plain'
    CHECK (consolidation IN ('plain', 'module_aware'));
-- Bumped on every layout import, so every replica reloads it.
ALTER TABLE sites ADD COLUMN layout_version bigint NOT NULL DEFAULT 0;

CREATE TABLE site_modules (
    site_id    text NOT NULL REFERENCES sites ON DELETE CASCADE,
    module_idx integer NOT NULL,
    module_id  text NOT NULL,
    footprint  geography(Polygon, 4326) NOT NULL,
    PRIMARY KEY (site_id, module_idx),
    UNIQUE (site_id, module_id)
);
CREATE INDEX site_modules_footprint ON site_modules USING gist (footprint);

-- The module an observation lies on (NULL: off the layout, or no layout).
ALTER TABLE observations ADD COLUMN module_idx integer;
