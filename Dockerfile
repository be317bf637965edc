# One image for the server and the worker (docker-compose.yml picks the command).
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends libegl1 libgl1 libgles2 libosmesa6 ffmpeg \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /srv/preflab
COPY pyproject.toml README.md ./
COPY preflab preflab
COPY app app
COPY trainer trainer
COPY templates templates
COPY static static
COPY migrations migrations
RUN pip install --no-cache-dir --index-url https://download.pytorch.org/whl/cpu torch==2.13.0 \
    && pip install --no-cache-dir -e .
ENV MUJOCO_GL=egl PREFLAB_DATA_DIR=/data
VOLUME /data
EXPOSE 8000
CMD ["preflab", "serve"]
