"""Link security: secret files, TLS contexts, MAVLink 2 signing (the ground receiver's checks are in ground.receiver).

See docs/security.md for the threat model and how to set each part up.
"""

from .secrets import CREDENTIALS_ENV, Secret, SecretFileError, check_secret_file, read_secret, resolve_secret_path

__all__ = ["Secret", "SecretFileError", "check_secret_file", "read_secret", "resolve_secret_path", "CREDENTIALS_ENV"]
