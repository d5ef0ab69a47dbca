"""Log readers: bytes to arrays, one module per format (meaning lives in logtools.channels)."""
