{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "04b4a64254b667378398d32585f6aa32ef8cddcdcd3813e0b6cfd9f3c3f8f06e",
  "key_id": "287ea0ee70e4b1e8",
  "signature": "IWuM3/vgc5lN3jGsQbZpzgVERTnS2VwOL6+ug2aBGU8uIEaTglI1y5m3FnIWU/Q/Q4nPWlrkZLObbm7zuCXcCQ=="
}
