"""An emulated Scorbot ACL controller on a pseudo-terminal."""
