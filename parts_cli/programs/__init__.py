"""Programs made from a contract: selector, verifier, reset program."""
