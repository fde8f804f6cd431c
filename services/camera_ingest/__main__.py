from services.runtime.entry import service_main

if __name__ == "__main__":
    raise SystemExit(
        service_main(
            "services.camera_ingest.service:CameraIngest", "services.camera_ingest.config:CameraIngestConfig"
        )
    )
