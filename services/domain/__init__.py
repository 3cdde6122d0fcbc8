"""The farm's domain, torch-free, shared by the API, the workers and the reconciler:

- `vocabulary`: job kinds, stages, states and error reasons (the enums the job store's columns are typed with);
- `stages`: the one registry of stage -> Celery task name -> queue, and each job kind's stage graph;
- `specs`: typed per-stage specs with `to_core()` (the lens_core config), composed into the job requests;
- `documents`: the versioned JSON documents stages hand each other (dataset manifest, metrics, chunk reports);
- `states`: the job state machine, every transition in one table, and the guarded UPDATEs that perform them;
- `text`: printable text (no control characters) for ids, names and URIs in request bodies.

It imports no torch, web, queue or broker library (pydantic and SQLAlchemy only); lens_core is imported only
inside `to_core()`.
"""
