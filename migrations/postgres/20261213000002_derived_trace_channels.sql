-- Channels of a trace that have no chunks (see migrations/sqlite/).
ALTER TABLE traces ADD COLUMN derived_json TEXT NOT NULL DEFAULT '[]';
