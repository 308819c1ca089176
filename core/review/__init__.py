"""The review loop's pure core: edit operations on colonies (`ops`) and each colony's confidence and
doubts (`confidence`). Nothing here imports services; everything is in mesh units (docs/review.md)."""
