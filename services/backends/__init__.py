"""Policy backends served by the action server (registered by name in `services.action_server.backend`)."""
