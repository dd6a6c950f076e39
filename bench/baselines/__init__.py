"""Reference methods we measure against (bench and evaluation only; never on the serving path)."""
