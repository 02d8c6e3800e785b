"""The transports and what they share: the runtime both fronts serve (bundle, filter, episodes,
engine, tokens), the HTTP face (FastAPI routes, the step route, the hardened uvicorn) and the
zenoh face (its session, endpoint and fleet membership). The only room that imports a transport
library; nothing below it imports it."""
