"""`python -m services.safety --run-id ID --endpoint tcp/127.0.0.1:PORT` (same as `cosim service safety`)."""

from services.runtime import main

if __name__ == "__main__":
    raise SystemExit(main("safety"))
