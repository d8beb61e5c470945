"""The jobs page, ``GET /ui``: one HTML page with its own script and style (no CDN: it works
offline), under a Content-Security-Policy that lets it load and call only this origin.

The page calls the public API like any client (``/v1/jobs``, its events and figures), sending the
API key it is given when keys are on; ``/ui/config.json`` tells it the endpoints' OpenAPI examples
(the same objects the OpenAPI document shows) and which job kinds have figures.
"""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Request, Response
from fastapi.responses import FileResponse, JSONResponse

from service.figures import KINDS

PAGE = Path(__file__).resolve().parents[2] / "static" / "ui"
#: only this origin: scripts, styles, calls; figures arrive as blobs made from this origin's answers
POLICY = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob:; connect-src 'self'; "
    "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
HEADERS = {"Content-Security-Policy": POLICY, "X-Content-Type-Options": "nosniff", "Referrer-Policy": "no-referrer"}

router = APIRouter(include_in_schema=False)


def _file(name: str, media_type: str) -> FileResponse:
    return FileResponse(PAGE / name, media_type=media_type, headers=HEADERS)


@router.get("/ui")
async def page() -> Response:
    return _file("index.html", "text/html; charset=utf-8")


@router.get("/ui/app.js")
async def script() -> Response:
    return _file("app.js", "text/javascript; charset=utf-8")


@router.get("/ui/app.css")
async def style() -> Response:
    return _file("app.css", "text/css; charset=utf-8")


@router.get("/ui/config.json")
async def config(request: Request) -> Response:
    examples = [
        {"kind": kind, "name": name, "summary": example["summary"], "value": example["value"]}
        for kind, ep in request.app.state.endpoints.items()
        for name, example in ep.examples.items()
    ]
    kinds = [k for k in KINDS if k in request.app.state.endpoints]
    return JSONResponse({"examples": examples, "figure_kinds": kinds}, headers=HEADERS)
