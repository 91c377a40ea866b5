# CPU image: the dashboard (`ledpretext serve`) on mounted data/ and runs/ folders.
# Build from the repository root:  docker build -f docker/Dockerfile -t ledpretext:cpu .
# Not built in the project's own environment (it has no Docker engine); linted with hadolint.
FROM python:3.11-slim-bookworm

# PyTorch's CPU-only wheels: a plain `pip install torch` would pull the multi-GB CUDA build.
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

RUN useradd --create-home --uid 1000 --shell /usr/sbin/nologin ledpretext
WORKDIR /opt/ledpretext

# Dependency layer first: it depends on pyproject.toml only, so a change to the source reuses it.
# Empty package folders let pip resolve and install the dependencies; the package itself is
# uninstalled again and comes with the source layer below.
COPY pyproject.toml README.md ./
RUN pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX_URL}" \
    && mkdir -p ledpretext app \
    && touch ledpretext/__init__.py app/__init__.py \
    && pip install "/opt/ledpretext[fast]" \
    && pip uninstall -y ledpretext \
    && rm -rf ledpretext app build

# Source layer.
COPY ledpretext ./ledpretext
COPY app ./app
COPY static ./static
# Editable, so that app/ finds static/ beside it (app/main.py: STATIC_DIR = app/../static).
RUN pip install --no-deps -e .

USER 1000:1000
VOLUME ["/data", "/runs"]
EXPOSE 8000 8081
# Inside the container the server listens on all interfaces (so the published port reaches it),
# which makes it require the access token: set LEDPRETEXT_TOKEN, or read the one it prints.
ENTRYPOINT ["ledpretext"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000", "--viser-port", "8081", "--data", "/data", "--runs", "/runs"]
