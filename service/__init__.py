"""The HTTP microservice around occupancy.engine (FastAPI + uvicorn): `occupancy serve`.

Modules: settings (OCCUPANCY_* variables and limits), schemas (pydantic request/response models), engine_adapter
(validated models in, numpy results out; no HTTP), routes (HTTP only; no tensors), responses (JSON array form or
.npz), limiter (bounded concurrency + wait queue -> 503), middleware (request id, streaming body limit, metrics,
JSON-lines access log, last-resort 500), errors (one error format), openapi (the committed document).

POST /occupancy takes `application/json` (images as base64 PNG/JPEG in `views[i].image`) or `multipart/form-data`
with one JSON part `request` (the same document without `views[i].image`) and one file part per view named
`image_0`, `image_1`, ... in the order of `views`:

    curl -F 'request=<request.json;type=application/json' -F image_0=@left.png -F image_1=@right.png \\
         http://127.0.0.1:8000/occupancy

Errors always look like {"detail": [{"field": "views[2].T_world_cam", "problem": "..."}], "request_id": "..."}.
"""

from occupancy.openmp import prefer_passive_workers

prefer_passive_workers()  # before any module of the service loads torch
