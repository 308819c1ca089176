"""The service: the FastAPI API (`api`), the Celery worker (`worker`), the SQL store (`store`), the web page (`web`)."""
