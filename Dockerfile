# One image for every kinestream service: `docker run kinestream <command> ...`.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY schemas ./schemas
COPY runtime ./runtime
COPY recording ./recording
COPY services ./services
# A fixed uid, so that a deployment can give it the private key of its role (compose.yaml).
RUN pip install --no-cache-dir . \
    && useradd --system --uid 10001 --home /var/lib/kinestream kinestream \
    && mkdir -p /var/lib/kinestream && chown kinestream /var/lib/kinestream
USER kinestream
ENTRYPOINT ["kinestream"]
