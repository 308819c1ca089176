"""Exports other tools read: TagLab projects, meshes with per-face colony and track ids."""
