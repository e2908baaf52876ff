//! Workspace-wide tests of TerraMesh (architecture rules, end-to-end pipelines); no library code.
