"""`python -m services.world --run-id ID --endpoint tcp/127.0.0.1:PORT` (same as `cosim service world`)."""

from services.runtime import main

if __name__ == "__main__":
    raise SystemExit(main("world"))
