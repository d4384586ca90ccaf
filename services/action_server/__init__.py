"""The gRPC ActionServer: a thin servicer over a PolicyBackend chosen by name."""
