"""The step engine and the state it commits: admission, the batch runner and its scheduler, the
episode store and the audit log. It reads the filter core and the wire, and knows nothing of the
transports: HTTP and zenoh (service.fronts) hand it parsed, checked steps."""
