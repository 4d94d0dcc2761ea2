# One image for every errxfer service; the command chooses it: `correct`, `track`, `view`, ...
FROM python:3.11-slim
ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1
WORKDIR /app
COPY pyproject.toml README.md ./
COPY errxfer ./errxfer
COPY schemas ./schemas
COPY services ./services
COPY deploy/scenarios ./deploy/scenarios
RUN pip install --no-cache-dir . \
 && useradd --system --uid 10001 --home /var/lib/errxfer errxfer \
 && mkdir -p /var/lib/errxfer /data && chown errxfer /var/lib/errxfer /data
USER errxfer
RUN rerun analytics disable >/dev/null 2>&1 || true
ENTRYPOINT ["errxfer"]
CMD ["--help"]
