"""The machine's floor for bench/load.py: the smallest ASGI application, served by the same
uvicorn (uvloop, httptools) as densitrack. Whatever latency it shows under a burst is the
machine's and the load generator's, not the service's."""

BODY = b'{"status":"ok"}'
HEADERS = [(b"content-type", b"application/json"), (b"content-length", str(len(BODY)).encode())]


async def app(scope, receive, send):
    if scope["type"] != "http":
        return
    await send({"type": "http.response.start", "status": 200, "headers": HEADERS})
    await send({"type": "http.response.body", "body": BODY})
