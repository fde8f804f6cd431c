from services.camera_ingest.config import CameraIngestConfig
from services.camera_ingest.service import CameraIngest
from services.runtime.entry import service_main

if __name__ == "__main__":
    raise SystemExit(service_main(CameraIngest, CameraIngestConfig))
