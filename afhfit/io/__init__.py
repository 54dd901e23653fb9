"""Reading and writing files: reference images (OpenImageIO) and presets (JSON, TOML, USD).

Every writer here is atomic: a failed write leaves no file behind and an old file untouched.
"""
