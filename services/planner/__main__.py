"""`python -m services.planner --run-id ID --endpoint tcp/127.0.0.1:PORT` (same as `cosim service planner`)."""

from services.runtime import main

if __name__ == "__main__":
    raise SystemExit(main("planner"))
