"""``zenloc view`` and ``zenloc record``: a read-only observer of a running service.

    zenoh (like any client; an operator login where access rules are on)
      └─ source.py      subscribes to every robot's pose, tf and map revision; queries status
                        and pose latency once a second, maps and loop closures only when a
                        revision says they changed (one query at a time)
    state.py            what is known of each robot (latest pose, trail, map, loops, status),
                        with per-consumer change tracking: updates are coalesced per robot
    web.py              Starlette + uvicorn: the page (static/, plain HTML/JS) and its WebSocket
    foxglove_bridge.py  the same data on Foxglove channels with Foxglove's schemas
    recorder.py         those channels into an MCAP file
    app.py              wires them together (ViewProcess, Recorder)

Nothing here publishes to the service or takes part in it: the view can only cost the service
the queries named above.
"""
