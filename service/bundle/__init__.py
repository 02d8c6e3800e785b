"""The bundle: the contract between training and the service (docs/bundle.md).

`manifest` is the schema, `loader` the verifying loader, `signature` the tamper check, `quality`
the held-out verdict, `check` the checker behind `python -m service.bundle check DIR`. The room
imports nothing of the service outside it: training and the clients read bundles with it alone.
"""
