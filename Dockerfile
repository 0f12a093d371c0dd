# Minimal image for the master; the multi-stage, non-root build comes with the deploy work (issue 10).
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends libusb-1.0-0 libgomp1 && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/kinemesh
COPY . .
RUN pip install --no-cache-dir .
CMD ["kinemesh", "studio", "--host", "0.0.0.0"]
