# System ROS 2 Jazzy image with the project's workspace built in /ws.
# Build from the repository root:  docker build -f docker/Dockerfile -t tmaml .
# For a CPU-only torch pass the extra index of PyTorch's CPU wheels:
#   docker build -f docker/Dockerfile --build-arg EXTRA_INDEX_URL=<index url> -t tmaml .
FROM ros:jazzy-ros-base

# Extra pip index (empty: PyPI only; PyPI's torch pin is the CUDA build).
ARG EXTRA_INDEX_URL=""
# Ubuntu 24.04's pip refuses system-wide installs (PEP 668); this is what rosdep's docs use.
ENV PIP_BREAK_SYSTEM_PACKAGES=1 \
    PIP_NO_CACHE_DIR=1 \
    PYTHONUNBUFFERED=1

RUN apt-get update \
    && apt-get install -y --no-install-recommends python3-pip python3-venv \
    && rm -rf /var/lib/apt/lists/*

COPY requirements/core.txt /tmp/requirements/core.txt
# numpy<2: the apt ROS message packages are compiled against Ubuntu's NumPy 1.x.
RUN pip install ${EXTRA_INDEX_URL:+--extra-index-url "$EXTRA_INDEX_URL"} \
        -r /tmp/requirements/core.txt 'numpy<2'

WORKDIR /ws
COPY ros2_ws/src ./src
RUN . /opt/ros/jazzy/setup.sh \
    && colcon build --event-handlers console_direct- --cmake-args -DBUILD_TESTING=OFF \
    && rm -rf build log

COPY docker/entrypoint.sh /entrypoint.sh
ENTRYPOINT ["/entrypoint.sh"]
CMD ["bash"]
