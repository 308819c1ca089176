"""Change between surveys of a site: registration, colony matching, transitions, tracks (docs/change.md)."""
