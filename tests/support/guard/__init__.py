"""The CAN interface guard (interface_guard) and the sitecustomize that installs it."""
