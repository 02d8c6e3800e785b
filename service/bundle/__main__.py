"""`python -m service.bundle check DIR [--key PUB]`: the checker (service/bundle/check.py)."""

from service.bundle.check import main

raise SystemExit(main())
