"""`python -m services.channel --run-id ID --endpoint tcp/127.0.0.1:PORT` (same as `cosim service channel`)."""

from services.runtime import main

if __name__ == "__main__":
    raise SystemExit(main("channel"))
