"""SQLAlchemy models and store logic: files, uploads' validation, colonies, edits; knows neither the routes nor the worker."""
