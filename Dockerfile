# One image for both the web service (`humanlike serve`) and the workers (`humanlike worker`).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    SDL_VIDEODRIVER=dummy \
    SDL_AUDIODRIVER=dummy \
    HUMANLIKE_HOST=0.0.0.0 \
    HUMANLIKE_DATA_DIR=/data

WORKDIR /srv/humanlike

# nginx: the reverse proxy in front of several web processes (`--web-processes`, docs/scaling.md).
RUN apt-get update \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends nginx \
    && rm -rf /var/lib/apt/lists/*

# Dependencies first (a layer that survives code changes), then the project itself, editable so
# that migrations/ and static/ are found next to the code.
COPY pyproject.toml README.md ./
RUN mkdir app agents games && pip install . && pip uninstall -y humanlike
COPY alembic.ini ./
COPY migrations ./migrations
COPY static ./static
COPY app ./app
COPY agents ./agents
COPY games ./games
# The measured results the product reads (the demo picker's warnings, agents.pipelines.measured).
COPY docs/results ./docs/results
RUN pip install --no-deps -e . \
    && useradd --create-home --uid 1000 humanlike \
    && mkdir -p /data && chown humanlike /data

USER humanlike
VOLUME ["/data"]
EXPOSE 8000
CMD ["humanlike", "serve"]
