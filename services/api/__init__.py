"""The FastAPI API: sites, surveys, uploads, jobs, colonies, reviews and exports (services/api/app.py builds it)."""
