"""The Celery worker: claims jobs, materializes their surveys, runs a handler per job kind, writes the results."""
