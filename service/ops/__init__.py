"""What operators and the process's own supervision need: metrics, rate-limited logs, the
garbage collector's policy and the stall watchdog. Imports nothing else of the service, so every
other room may use it."""
