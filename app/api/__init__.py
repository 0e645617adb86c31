"""The robot-facing API: robots place symbols in workspace coordinates over the network.

* :mod:`app.api.schema`: the JSON schemas, the OpenAPI document, strict parsing;
* :mod:`app.api.scene`: the robot scene (symbols, TTL, heartbeats, blink) and its rendering;
* :mod:`app.api.robot_frame`: registering ``T_plane_robot``;
* :mod:`app.api.service`: the aiohttp service (HTTP commands, WebSocket events);
* :mod:`app.api.auth`: the bearer token file;
* :mod:`app.api.client`: a small client for robot programs.

See ``docs/robot-api.md``.
"""
