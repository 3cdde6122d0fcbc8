"""Alembic migrations of the job store. `services.db.session` runs them (at API start-up and by `lens admin
migrate`); add a revision with `lens admin migrate revision -m "what changes"` and edit it by hand."""
