"""reeflift's library: pure numpy / torch / Open3D, no web, database or task-queue imports (docs/interfaces.md)."""
