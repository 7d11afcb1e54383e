"""Settings, the SQL store, the queue client and MLflow tracking: everything around the science core."""
