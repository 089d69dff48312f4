-- Channels of a trace that have no chunks: the server rebuilds them on read from the other
-- channels and the run's scenario (`rovlab_sim::trace::derive_channels`). `columns_json` still
-- names every channel; a chunk's `channel` is its index there. Traces stored before this kept
-- every channel.
ALTER TABLE traces ADD COLUMN derived_json TEXT NOT NULL DEFAULT '[]';
