"""The real-time core: the deadline loop, safety, real-time policy, operator, events, records."""
