"""The FastAPI service: settings, routes, the session registry and the websocket loop.
Routes stay thin and call fusion's Reconstruction."""
