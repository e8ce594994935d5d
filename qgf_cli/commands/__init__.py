"""One module per `qgf` command; each exposes `command` (or `app` for a group)."""
