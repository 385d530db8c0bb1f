# Build and test the package as a ROS 2 Jazzy user would: rosdep for what apt has, a
# virtual environment over the system Python for the rest (gtsam without the pytest it
# declares, numpy pinned to the ROS one), colcon build and colcon test.
name: ros

on:
  push:
  pull_request:

jobs:
  jazzy:
    runs-on: ubuntu-24.04
    container: ros:jazzy
    timeout-minutes: 60
    defaults:
      run:
        shell: bash
    steps:
      - uses: actions/checkout@v4
        with:
          path: src/vio_backend

      - name: System dependencies (rosdep)
        run: |
          apt-get update
          rosdep update --rosdistro jazzy
          rosdep install --from-paths src --ignore-src -y --rosdistro jazzy
          apt-get install -y --no-install-recommends python3-venv python3-pip

      - name: Python dependencies beside the ROS Python
        run: |
          python3 -m venv --system-site-packages venv
          touch venv/COLCON_IGNORE
          source venv/bin/activate
          pip install --no-deps gtsam==4.3.0
          pip install rosbags evo opencv-python-headless \
              "numpy==$(python3 -c 'import numpy; print(numpy.__version__)')"
          python -c "import numpy, pytest, gtsam, cv2, rosbags; \
              print('numpy', numpy.__version__, 'pytest', pytest.__version__, 'cv2', cv2.__version__)"

      - name: Build
        run: |
          source /opt/ros/jazzy/setup.bash
          source venv/bin/activate
          python -m colcon build --packages-select vio_backend --event-handlers console_cohesion+

      - name: Test
        run: |
          source /opt/ros/jazzy/setup.bash
          source venv/bin/activate
          source install/setup.bash
          python -m colcon test --packages-select vio_backend --event-handlers console_direct+
          colcon test-result --verbose
