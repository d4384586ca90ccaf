"""The supervisor service: per-episode sessions, the gRPC servicer, the REST API and the live page.

The method it runs (quality, references, recovery targets, agentic policies) is `agentic_exec.method`.
"""
