-- The accumulator is only ever read back by pvfleet: keep it as bytes (its JSON text)
-- instead of jsonb, which PostgreSQL would parse and re-encode on every write. Measured in
-- docs/BENCHMARKS.md (the defect upsert dominated a big flight's transaction).
ALTER TABLE defects ALTER COLUMN acc TYPE bytea USING convert_to(acc::text, 'UTF8');
