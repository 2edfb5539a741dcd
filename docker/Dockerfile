# One image for every aeroswarm process; docker/compose.yaml picks the command per service.
# Built in two stages: the first has a C compiler, so the control math is compiled with mypyc
# (autopilot/_native.py); the second installs the wheels it made and has no compiler.
FROM python:3.11-slim AS build
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml setup.py README.md ./
COPY autopilot ./autopilot
COPY gcs ./gcs
COPY sim ./sim
RUN pip wheel --no-cache-dir --wheel-dir /wheels .

FROM python:3.11-slim
WORKDIR /app
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir /wheels/*.whl && rm -rf /wheels
COPY scenarios ./scenarios
# HIL (world), companion links, GCS link, Zenoh router, recorder.
EXPOSE 4560-4660/tcp 14540-14640/udp 7447/tcp 15550/udp
ENTRYPOINT []
CMD ["aeroswarm", "--help"]
