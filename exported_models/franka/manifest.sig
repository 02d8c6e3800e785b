{
  "format": "skeptic-bundle-signature/1",
  "algorithm": "ed25519",
  "digest": "6aaa781636ed6e9d40661f6e79815b17d81b5e22623b55a95df04850219a68db",
  "key_id": "8ab435ed14df16e0",
  "signature": "IQj/y5dOxKJkPRYZ87K7UQ5gZvkAfBJIWFTPW93udGNCwkS/yZBiRxXXtxxuB7kREFOCu/yCoGkJuf7xAC2TAg=="
}
