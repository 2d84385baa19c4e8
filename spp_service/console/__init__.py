"""The operator console: the cell in a browser page (``spp console``).

A small ASGI application (Starlette, served by uvicorn) that joins the cell
over Zenoh through :mod:`spp_service.ops.client`, the same operator client as
``spp dispatch`` / ``status`` / ``estop``, or replays a recorded run. The
page (``static/``, shipped in the package: it needs no internet) draws the
arms' capsules, which the server computes with the planner's own forward
kinematics (:func:`spp_service.model.robot.capsules`), and gets a frame over a
WebSocket at 10 Hz.

Modules: :mod:`.scene` (the cell's static description and the capsules of a
frame), :mod:`.live` (a live cell), :mod:`.replay` (a trace or an MCAP
recording with a time slider, its events and its closest approach),
:mod:`.recorded` (a recording read for the replay), :mod:`.closest` (where two
arms come closest), :mod:`.app` (routes, login, WebSocket), :mod:`.server`
(binding rules and uvicorn).
"""
