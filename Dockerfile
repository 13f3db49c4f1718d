# One image for both Python services of docker-compose.yml: `pmu-emulator` and `dse-stream`
# (and the Rerun web viewer, which ships inside the rerun-sdk wheel as the `rerun` command).
#
#   docker build -t dse-stream .                                   # from python:3.11-slim
#   docker build --build-arg BASE_IMAGE=my-registry/python:3.11 .  # any base with python3 >= 3.11 and venv
#
# PIP_INSTALL_ARGS is passed to pip as is. Offline builds use a wheelhouse placed in the build context:
#   pip download -d wheelhouse . 'setuptools>=68' wheel
#   docker build --build-arg PIP_INSTALL_ARGS="--no-index --find-links=/src/wheelhouse" .
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}

ARG PIP_INSTALL_ARGS=""

ENV VIRTUAL_ENV=/opt/dse-stream \
    PATH=/opt/dse-stream/bin:$PATH \
    HOME=/home/dse \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLCONFIGDIR=/tmp/matplotlib \
    NUMBA_CACHE_DIR=/opt/dse-stream/numba-cache

COPY . /src
RUN python3 -m venv "$VIRTUAL_ENV" \
    && "$VIRTUAL_ENV/bin/pip" install --no-cache-dir $PIP_INSTALL_ARGS /src \
    && rm -rf /src \
    && mkdir -p /data /home/dse "$NUMBA_CACHE_DIR" \
    && chown 10001:10001 /data /home/dse "$NUMBA_CACHE_DIR"

# An unprivileged user; /data is where the estimator writes its .rrd and estimate files.
USER 10001:10001
# Compile the filters' and the model's numba kernels now, into the image's cache: a container then starts
# estimating in seconds instead of compiling for a minute or more (a CPU unlike the build machine's
# recompiles into the same, writable, cache). Nobody can answer the Rerun viewer's first-run usage-data
# question inside a container: opt out.
RUN python -c "from dse_stream.estimation import model, registry; print('numba kernels compiled in %.0f s' % (model.warm_up() + registry.warm_up()))" \
    && rerun analytics disable
WORKDIR /data
VOLUME ["/data"]

# 4712/tcp C37.118 commands+data, 4713/udp C37.118 data, 9108 metrics, 9090 + 9876 Rerun web viewer + gRPC.
EXPOSE 4712/tcp 4713/udp 9108/tcp 9090/tcp 9876/tcp

CMD ["dse-stream", "--help"]
