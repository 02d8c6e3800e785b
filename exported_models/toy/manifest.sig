{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "de61d7b1d1b2e84036d6a2d70fb869798aa14b8292dbdb5926951e99bd0de055",
  "key_id": "287ea0ee70e4b1e8",
  "signature": "PZk5hVGdw4Tb2D5T92mpGb6DULibMbgJGBBK8ZHAVmcqkYAbvSuSSwPZtijsPHNYUiy7slN8KYtgD4rXHdbWDw=="
}
