{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "04b4a64254b667378398d32585f6aa32ef8cddcdcd3813e0b6cfd9f3c3f8f06e",
  "key_id": "2a765bda3671f2a9",
  "signature": "x4zCGWvccCS6HGaxagUiD5q83RzopTXYRhFRbi0qxHVvOqoVN1rgb/uRCntAsMMjVFVcGVmVoD/lZQJ1teZBDA=="
}
