# One image for the server, the worker and the migration step (docker-compose.yml picks the command).
FROM python:3.11-slim
# MuJoCo renders clips headless through EGL on Mesa's software rasteriser (llvmpipe);
# OSMesa is the fallback (MUJOCO_GL=osmesa). imageio-ffmpeg brings its own ffmpeg.
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri libgles2 libosmesa6 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /srv/preflab
COPY pyproject.toml README.md ./
COPY preflab preflab
COPY app app
COPY trainer trainer
COPY templates templates
COPY static static
COPY migrations migrations
# The CPU build of torch first, so that installing preflab does not pull a multi-GB CUDA one.
# Editable install: app/ finds templates/, static/ and migrations/ next to it in /srv/preflab.
RUN pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu torch==2.13.0 \
    && pip install --no-cache-dir -e .
ENV MUJOCO_GL=egl PREFLAB_DATA_DIR=/data PREFLAB_HOST=0.0.0.0
VOLUME /data
EXPOSE 8000
CMD ["preflab", "serve"]
