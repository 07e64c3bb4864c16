# syntax=docker/dockerfile:1
# Build: docker build -t caldec .    Run: docker run -p 8000:8000 -e CALDEC_DATABASE_URL=... caldec
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md alembic.ini ./
COPY caldec ./caldec
COPY models ./models
COPY service ./service
COPY migrations ./migrations
COPY experiments ./experiments
COPY cli ./cli
RUN python -m venv /opt/venv \
 && /opt/venv/bin/pip install --no-cache-dir --upgrade pip \
 && /opt/venv/bin/pip install --no-cache-dir --extra-index-url https://download.pytorch.org/whl/cpu ".[fast,inventory]"

FROM python:3.11-slim AS runtime
RUN useradd --create-home --uid 10001 caldec
COPY --from=build /opt/venv /opt/venv
WORKDIR /home/caldec
USER caldec
ENV PATH=/opt/venv/bin:$PATH \
    CALDEC_HOST=0.0.0.0 \
    CALDEC_PORT=8000 \
    CALDEC_DATABASE_URL=sqlite:////home/caldec/caldec.db \
    NUMBA_CACHE_DIR=/home/caldec/.cache/numba
EXPOSE 8000
HEALTHCHECK CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"
CMD ["sh", "-c", "caldec migrate && caldec serve"]
