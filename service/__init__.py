"""Skeptic's runtime, in rooms (docs/design.md, "The house"): `ops`, `bundle`, `wire`, `core`,
`engine` and `fronts`, each importing only the rooms before it; `python -m service` runs them as
one process. No torch, no simulator."""
