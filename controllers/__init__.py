from controllers import pure_pursuit  # noqa: F401
