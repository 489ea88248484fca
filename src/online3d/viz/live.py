"""Live viewing of a stream in rerun (``online3d run --viewer [spawn | web | URL]``).

The live viewer gets exactly what the ``.rrd`` file gets (one :class:`StreamRecorder` with two
sinks): colour, depth, the labelled fused scene, boxes, instances, the camera path and the
latency plot (``metrics/latency_ms``).

- ``spawn``: start the native rerun viewer (needs a screen) and stream to it.
- ``web``: serve the stream on localhost (gRPC, port 9876) and a web viewer (port 9090) for a
  headless robot: open the printed address in a browser (through an SSH tunnel:
  ``ssh -L 9090:localhost:9090 -L 9876:localhost:9876 robot``).
- a URL (``rerun+http://host:9876/proxy``): stream to a viewer already running there
  (``rerun`` on a laptop, say).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from online3d.optional import require

VIEWER_MODES = ("spawn", "web")
WEB_PORT = 9090
GRPC_PORT = 9876


def viewer_sinks(spec: str, report: Callable[[str], None] = print) -> Callable[[Any], list[Any]]:
    """The ``live=`` argument of :class:`online3d.viz.recording.StreamRecorder` for ``spec``
    (``"spawn"``, ``"web"`` or a viewer URL)."""
    rr = require("rerun", "the live viewer")

    if spec == "spawn":

        def spawn(rec: Any) -> list[Any]:
            try:
                rec.spawn(port=GRPC_PORT, connect=False)
            except Exception as e:  # rerun raises RuntimeError / OSError / its own
                raise RuntimeError(
                    f"--viewer spawn: cannot start the rerun viewer ({e}); on a machine without "
                    "a screen use --viewer web, or open the saved .rrd later"
                ) from e
            return [rr.GrpcSink(f"rerun+http://127.0.0.1:{GRPC_PORT}/proxy")]

        return spawn
    if spec == "web":

        def web(rec: Any) -> list[Any]:
            sink = rr.GrpcServerSink(bind_ip="127.0.0.1", port=GRPC_PORT)
            url = f"rerun+http://127.0.0.1:{GRPC_PORT}/proxy"
            rr.serve_web_viewer(web_port=WEB_PORT, open_browser=False, connect_to=url)
            report(f"live view: open http://localhost:{WEB_PORT}/?url={url} in a browser")
            return [sink]

        return web
    if "://" in spec:
        return lambda rec: [rr.GrpcSink(spec)]
    raise ValueError(
        f"--viewer {spec!r}: expected spawn, web or a viewer URL such as "
        "rerun+http://192.168.1.10:9876/proxy"
    )


def memory_sink(holder: list[Any]) -> Callable[[Any], list[Any]]:
    """A ``live=`` that streams into memory (rerun's binary stream, appended to ``holder``):
    what a live viewer would receive, for tests."""

    def make(rec: Any) -> list[Any]:
        stream = rec.binary_stream()
        holder.append(stream)
        return [stream]

    return make
