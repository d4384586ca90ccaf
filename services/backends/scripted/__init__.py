"""The `scripted` backend: a closed-loop, state-based LIBERO expert that uses privileged
object state and stands in for a visuomotor policy (see `backend.ScriptedBackend`)."""
