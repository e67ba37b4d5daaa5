// murso-run: run a murso-edge ncnn deploy bundle on a folder of images, on a board without Python.
//
// The C++ twin of the bundle's run.py (src/murso_edge/board/runtime.py), for the ncnn bundle layout
// (docs/deploy.md, "ncnn bundle layout"). It
//  1. checks manifest.json: format, every listed file's size and sha256, the manifest's own bundle_digest
//     (sha256 of its canonical JSON without bundle_digest and signature), and refuses any file or folder in the
//     bundle that the manifest does not list (always: nothing runs beside the hashed files);
//  2. with --trust KEY.pub, requires a valid Ed25519 signature of that digest by the key (libsodium);
//  3. bounds each image by its header (JPEG, PNG, BMP; at most 4096 x 4096 pixels, each side >= 16) and refuses a
//     truncated one, decodes it with ncnn's copy of stb_image, and pre-processes it as preprocess.json says:
//     "area" (OpenCV's INTER_AREA when shrinking, INTER_LINEAR when enlarging, as run.py) or "pil_bilinear"
//     (Pillow's antialiased bilinear, bit-exact with data/pil_resize.py), grey -> 3 channels, (x / 255 - mean) / std;
//  4. runs the network (the verified bytes, never a second read of the files) and decodes the pose as the float
//     model does: softmax over the kept bins, Markley's average (the unit eigenvector of the largest eigenvalue of
//     sum_k w_k h_k h_k^T, by Jacobi rotations in double), q[0] >= 0; position xyz or uv_logz;
//  5. writes the Kelvins CSV exactly as run.py does (no header; filename, qw, qx, qy, qz with 8 decimals, x, y, z
//     with 6), to a temporary file renamed into place; an output never replaces an input.
// Every expected failure is one "murso-run: error: ..." line on stderr and exit code 2 (130 / 143 for SIGINT /
// SIGTERM); nothing half written is left behind.

#include <dirent.h>
#include <fcntl.h>
#include <signal.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <map>
#include <set>
#include <string>
#include <vector>

#include <nlohmann/json.hpp>
#include <sodium.h>

#include "cpu.h"
#include "net.h"
#include "stb_image.h"

#include "murso_run.h"

using json = nlohmann::json;

namespace murso {

// ------------------------------------------------------------------------------------------------ constants (run.py)

static const char* const BUNDLE_FORMAT = "murso-edge-bundle";
static const char* const MANIFEST = "manifest.json";
static const char* const PREPROCESS_FILE = "preprocess.json";
static const char* const DECODING_FILE = "decoding.json";
static const char* const SIGNATURE_CONTEXT = "murso-edge bundle digest, ed25519 v2\n";
static const long long MAX_IMAGE_PIXELS = 4096LL * 4096LL;
static const int MIN_IMAGE_SIDE = 16;
static const long long MAX_IMAGE_BYTES = 256LL << 20;
static const long long MAX_JSON_BYTES = 64LL << 20;
static const long long MAX_KEY_FILE_BYTES = 64LL << 10;
static const char* const IMAGE_SUFFIXES[] = {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff"};

// ------------------------------------------------------------------------------------------------ small helpers

static std::string join(const std::string& dir, const std::string& name) {
    if (dir.empty()) return name;
    return dir.back() == '/' ? dir + name : dir + "/" + name;
}

static std::string hex(const unsigned char* p, size_t n) {
    static const char* d = "0123456789abcdef";
    std::string s(n * 2, '0');
    for (size_t i = 0; i < n; i++) {
        s[2 * i] = d[p[i] >> 4];
        s[2 * i + 1] = d[p[i] & 15];
    }
    return s;
}

std::string sha256_hex(const std::string& data) {
    unsigned char out[crypto_hash_sha256_BYTES];
    crypto_hash_sha256(out, reinterpret_cast<const unsigned char*>(data.data()), data.size());
    return hex(out, sizeof out);
}

static bool is_dir(const std::string& p) {
    struct stat st;
    return stat(p.c_str(), &st) == 0 && S_ISDIR(st.st_mode);
}

static bool is_file(const std::string& p) {
    struct stat st;
    return stat(p.c_str(), &st) == 0 && S_ISREG(st.st_mode);
}

// The whole file, refusing anything larger than `limit` bytes (a bounded read, then one check of the size).
static std::string read_file(const std::string& path, long long limit, const char* what) {
    int fd = open(path.c_str(), O_RDONLY | O_CLOEXEC);
    if (fd < 0) throw Error(path + ": " + std::strerror(errno));
    struct stat st;
    if (fstat(fd, &st) != 0 || !S_ISREG(st.st_mode)) {
        close(fd);
        throw Error(path + ": not a regular file");
    }
    if (st.st_size > limit) {
        close(fd);
        throw Error(path + ": " + std::to_string(st.st_size) + " bytes, more than the " + std::to_string(limit) +
                    " " + what + " may have here");
    }
    std::string data;
    data.reserve(static_cast<size_t>(st.st_size));
    char buf[1 << 16];
    for (;;) {
        ssize_t n = read(fd, buf, sizeof buf);
        if (n < 0) {
            if (errno == EINTR) continue;
            int e = errno;
            close(fd);
            throw Error(path + ": " + std::strerror(e));
        }
        if (n == 0) break;
        data.append(buf, static_cast<size_t>(n));
        if (static_cast<long long>(data.size()) > limit) {
            close(fd);
            throw Error(path + ": grew past " + std::to_string(limit) + " bytes while being read");
        }
    }
    close(fd);
    return data;
}

static std::string repr(const json& v) {
    std::string s = v.dump();
    return s.size() > 80 ? s.substr(0, 77) + "..." : s;
}

// ------------------------------------------------------------------------------------------------ manifest

// Python's json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=True) of the manifest without
// bundle_digest and signature. nlohmann's objects are std::maps (keys in byte order, which for UTF-8 is code-point
// order, Python's sort order); ensure_ascii escapes as Python does; doubles print in the shortest round-trip form as
// Python's repr does (both switch to exponent form outside 1e-5 ... 1e16).
std::string canonical_manifest(const json& manifest) {
    json body = manifest;
    body.erase("bundle_digest");
    body.erase("signature");
    return body.dump(-1, ' ', true);
}

std::string bundle_digest(const json& manifest) { return "sha256:" + sha256_hex(canonical_manifest(manifest)); }

static bool plain_name(const std::string& name) {
    return !name.empty() && name != "." && name != ".." && name != MANIFEST && name.find('/') == std::string::npos &&
           name.find('\\') == std::string::npos && name.find('\0') == std::string::npos;
}

static bool is_int(const json& v) { return v.is_number_integer() || v.is_number_unsigned(); }

static json parse_json(const std::string& data, const std::string& where, const char* what) {
    json j = json::parse(data, nullptr, false);
    if (j.is_discarded()) throw Error(where + ": malformed " + what + " (not JSON)");
    if (!j.is_object()) throw Error(where + ": malformed " + what + " (expected a JSON object)");
    return j;
}

json read_manifest(const std::string& bundle) {
    const std::string man_path = join(bundle, MANIFEST);
    if (!is_file(man_path)) throw Error(man_path + ": manifest not found (not a murso-edge bundle?)");
    json m = parse_json(read_file(man_path, MAX_JSON_BYTES, "a manifest"), man_path, "manifest");
    if (!m.contains("format") || m["format"] != BUNDLE_FORMAT)
        throw Error(man_path + ": format " + (m.contains("format") ? repr(m["format"]) : "None") + " is not '" +
                    BUNDLE_FORMAT + "'");
    json version = m.contains("format_version") ? m["format_version"] : json(1);
    if (!is_int(version) || (version.get<long long>() != 1 && version.get<long long>() != 2))
        throw Error(man_path + ": format_version " + repr(version) +
                    " is not one this murso-run reads (1, 2); use the murso-run of the murso-edge that exported it");
    if (!m.contains("files") || !m["files"].is_object() || m["files"].empty())
        throw Error(man_path + ": 'files' lists nothing to verify (a manifest must hash the bundle's files)");
    for (auto it = m["files"].begin(); it != m["files"].end(); ++it) {
        const std::string& name = it.key();
        if (!plain_name(name)) throw Error(man_path + ": file name '" + name + "' is not a plain file name inside the bundle");
        const json& e = it.value();
        if (!e.is_object()) throw Error(man_path + ": files['" + name + "'] must be a mapping with 'sha256' and 'bytes'");
        bool ok = e.contains("sha256") && e["sha256"].is_string() && e["sha256"].get<std::string>().size() == 64;
        if (ok)
            for (char c : e["sha256"].get<std::string>()) ok = ok && (std::isdigit((unsigned char)c) || (c >= 'a' && c <= 'f'));
        if (!ok) throw Error(man_path + ": files['" + name + "'].sha256 is not a sha256 hex digest");
        if (e.contains("bytes") && !e["bytes"].is_null() &&
            !(e["bytes"].is_number_unsigned() || (e["bytes"].is_number_integer() && e["bytes"].get<long long>() >= 0)))
            throw Error(man_path + ": files['" + name + "'].bytes must be a non-negative integer");
    }
    if (m.contains("backend") && m["backend"] != "ncnn")
        throw Error(man_path + ": backend " + repr(m["backend"]) +
                    " is not 'ncnn'; murso-run runs ncnn bundles (run an onnxruntime bundle with its run.py)");
    if (!m.contains("backend"))
        throw Error(man_path + ": an onnxruntime bundle (no 'backend': 'ncnn'); run it with its run.py, or export "
                               "with --backend ncnn for murso-run");
    for (const char* key : {"model", "weights", "backend_config"})
        if (!m.contains(key) || !m[key].is_string())
            throw Error(man_path + ": '" + key + "' must name a file of the bundle");
    const std::pair<const char*, std::string> roles[] = {
        {"model", m["model"].get<std::string>()},
        {"weights", m["weights"].get<std::string>()},
        {"backend configuration", m["backend_config"].get<std::string>()},
        {"pre-processing", PREPROCESS_FILE},
        {"decoding", DECODING_FILE}};
    for (const auto& r : roles)
        if (!m["files"].contains(r.second))
            throw Error(man_path + ": the " + r.first + " file '" + r.second + "' is not among the hashed files");
    if (m.contains("bundle_digest") && !m["bundle_digest"].is_null() && m["bundle_digest"] != bundle_digest(m))
        throw Error(man_path + ": bundle_digest does not match the manifest's content (corrupted manifest)");
    return m;
}

static std::vector<std::string> list_dir(const std::string& dir) {
    std::vector<std::string> names;
    DIR* d = opendir(dir.c_str());
    if (!d) throw Error(dir + ": " + std::strerror(errno));
    while (struct dirent* e = readdir(d)) {
        std::string n = e->d_name;
        if (n != "." && n != "..") names.push_back(n);
    }
    closedir(d);
    std::sort(names.begin(), names.end());
    return names;
}

Bundle verify_bundle(const std::string& bundle, const std::string* expect_digest) {
    Bundle b;
    b.dir = bundle;
    if (!is_dir(bundle)) throw Error(bundle + ": bundle folder not found");
    b.manifest = read_manifest(bundle);
    std::vector<std::string> extra;
    for (const auto& n : list_dir(bundle))
        if (n != MANIFEST && !b.manifest["files"].contains(n)) extra.push_back(n);
    if (!extra.empty()) {
        std::string names;
        for (const auto& n : extra) names += (names.empty() ? "" : ", ") + n;
        throw Error(bundle + ": " + names +
                    ": not listed in the manifest (dropped into the bundle after it was made); refusing to run beside "
                    "unlisted files: remove them or re-export");
    }
    for (auto it = b.manifest["files"].begin(); it != b.manifest["files"].end(); ++it) {
        const std::string p = join(bundle, it.key());
        if (!is_file(p)) throw Error(p + ": listed in the manifest but missing");
        const json& e = it.value();
        long long limit = e.contains("bytes") && is_int(e["bytes"]) ? e["bytes"].get<long long>() : (1LL << 34);
        std::string data;
        try {
            data = read_file(p, limit, "this listed file");
        } catch (const Error&) {
            throw Error(p + ": larger than the " + std::to_string(limit) + " bytes the manifest says (corrupted or replaced file)");
        }
        if (e.contains("bytes") && is_int(e["bytes"]) && static_cast<long long>(data.size()) != limit)
            throw Error(p + ": " + std::to_string(data.size()) + " bytes, the manifest says " + std::to_string(limit) +
                        " (corrupted or replaced file)");
        if (sha256_hex(data) != e["sha256"].get<std::string>())
            throw Error(p + ": sha256 does not match the manifest (corrupted or replaced file)");
        b.files[it.key()] = std::move(data);
    }
    b.digest = bundle_digest(b.manifest);
    if (expect_digest) {
        std::string want = *expect_digest, got = b.digest.substr(7);
        if (want.rfind("sha256:", 0) == 0) want = want.substr(7);
        if (want != got) throw Error(bundle + ": bundle digest " + b.digest + " is not the expected " + *expect_digest);
    }
    return b;
}

// ------------------------------------------------------------------------------------------------ signatures

static bool base64_decode(const std::string& in, std::string& out) {
    std::vector<unsigned char> bin(in.size());
    size_t len = 0;
    if (sodium_base642bin(bin.data(), bin.size(), in.data(), in.size(), " \t\r\n", &len, nullptr,
                          sodium_base64_VARIANT_ORIGINAL) != 0)
        return false;
    out.assign(reinterpret_cast<char*>(bin.data()), len);
    return true;
}

std::array<unsigned char, 32> read_public_key(const std::string& path) {
    if (!is_file(path)) throw Error(path + ": public key file not found");
    std::string data = read_file(path, MAX_KEY_FILE_BYTES, "a public key file");
    if (data.find("PRIVATE KEY") != std::string::npos)
        throw Error(path + ": a private key; the board needs only the public key (KEY.pub from murso-edge keygen), "
                           "and the private key should stay on the signing host");
    const std::string begin = "-----BEGIN PUBLIC KEY-----", end = "-----END PUBLIC KEY-----";
    size_t a = data.find(begin), z = data.find(end);
    // SubjectPublicKeyInfo of an Ed25519 key: SEQUENCE { SEQUENCE { OID 1.3.101.112 } BIT STRING (32 bytes) }
    static const unsigned char prefix[12] = {0x30, 0x2a, 0x30, 0x05, 0x06, 0x03, 0x2b, 0x65, 0x70, 0x03, 0x21, 0x00};
    std::string der;
    if (a == std::string::npos || z == std::string::npos || z < a ||
        !base64_decode(data.substr(a + begin.size(), z - a - begin.size()), der) || der.size() != 44 ||
        std::memcmp(der.data(), prefix, sizeof prefix) != 0)
        throw Error(path + ": not an Ed25519 public key in PEM form (what 'murso-edge keygen --out KEY' writes as KEY.pub)");
    std::array<unsigned char, 32> key;
    std::memcpy(key.data(), der.data() + 12, 32);
    return key;
}

void check_signature(const json& manifest, const std::array<unsigned char, 32>& key, const std::string& man_path) {
    if (!manifest.contains("signature") || manifest["signature"].is_null())
        throw Error(man_path + ": the bundle is not signed, and --trust requires a signed bundle");
    const json& sig = manifest["signature"];
    if (sig.is_object() && sig.contains("alg") && sig["alg"] == "hmac-sha256")
        throw Error(man_path + ": signed with HMAC-SHA256, which murso-run does not trust; re-sign it with an Ed25519 "
                               "key ('murso-edge sign --bundle BUNDLE --key KEY') and give the board KEY.pub");
    if (!sig.is_object() || !sig.contains("algorithm") || sig["algorithm"] != "ed25519" ||
        !sig.contains("public_key_sha256") || !sig["public_key_sha256"].is_string() || !sig.contains("value") ||
        !sig["value"].is_string())
        throw Error(man_path + ": unsupported or malformed signature (expected {algorithm: 'ed25519', "
                               "public_key_sha256, value})");
    std::string mine = sha256_hex(std::string(reinterpret_cast<const char*>(key.data()), key.size()));
    std::string theirs = sig["public_key_sha256"].get<std::string>();
    if (theirs != mine)
        throw Error(man_path + ": signed with key " + theirs.substr(0, 16) + "..., not with the trusted key " +
                    mine.substr(0, 16) + "...");
    const std::string value = sig["value"].get<std::string>();
    unsigned char raw[64];
    size_t len = 0;
    bool ok = value.size() == 128 &&
              sodium_hex2bin(raw, sizeof raw, value.data(), value.size(), nullptr, &len, nullptr) == 0 && len == 64;
    const std::string msg = std::string(SIGNATURE_CONTEXT) + bundle_digest(manifest);
    if (!ok || crypto_sign_verify_detached(raw, reinterpret_cast<const unsigned char*>(msg.data()), msg.size(),
                                           key.data()) != 0)
        throw Error(man_path + ": signature does not match the bundle digest (tampered bundle)");
}

// ------------------------------------------------------------------------------------------------ bundle contents

static bool finite_numbers(const json& v, size_t n) {
    if (!v.is_array() || v.size() != n) return false;
    for (const auto& x : v)
        if (!x.is_number() || !std::isfinite(x.get<double>())) return false;
    return true;
}

Preprocess read_preprocess(const std::string& data, const std::string& where) {
    json p = parse_json(data, where, "pre-processing file");
    Preprocess pre;
    for (const char* k : {"input_width", "input_height"}) {
        if (!p.contains(k) || !is_int(p[k]) || p[k].get<long long>() < 1 || p[k].get<long long>() > 16384)
            throw Error(where + ": '" + k + "' must be an integer between 1 and 16384, got " +
                        (p.contains(k) ? repr(p[k]) : "None"));
    }
    pre.width = p["input_width"].get<int>();
    pre.height = p["input_height"].get<int>();
    if (!p.contains("grayscale_to_rgb") || !p["grayscale_to_rgb"].is_boolean())
        throw Error(where + ": 'grayscale_to_rgb' must be true or false");
    pre.grayscale = p["grayscale_to_rgb"].get<bool>();
    for (const char* k : {"mean", "std"})
        if (!p.contains(k) || !finite_numbers(p[k], 3))
            throw Error(where + ": '" + k + "' must be three finite numbers, got " + (p.contains(k) ? repr(p[k]) : "None"));
    for (int c = 0; c < 3; c++) {
        pre.mean[c] = static_cast<float>(p["mean"][c].get<double>());
        pre.std[c] = static_cast<float>(p["std"][c].get<double>());
        if (!(p["std"][c].get<double>() > 0)) throw Error(where + ": every 'std' value must be > 0");
    }
    std::string method = "area";
    if (p.contains("resize_method")) {
        if (!p["resize_method"].is_string() ||
            (p["resize_method"] != "area" && p["resize_method"] != "pil_bilinear"))
            throw Error(where + ": 'resize_method' must be one of ('area', 'pil_bilinear'), got " + repr(p["resize_method"]));
        method = p["resize_method"].get<std::string>();
    }
    pre.pil_bilinear = method == "pil_bilinear";
    return pre;
}

Decoding read_decoding(const std::string& data, const std::string& where, size_t n_logits) {
    json d = parse_json(data, where, "decoding file");
    Decoding dec;
    if (!d.contains("position_encoding") || (d["position_encoding"] != "xyz" && d["position_encoding"] != "uv_logz"))
        throw Error(where + ": 'position_encoding' must be 'xyz' or 'uv_logz', got " +
                    (d.contains("position_encoding") ? repr(d["position_encoding"]) : "None"));
    dec.uv_logz = d["position_encoding"] == "uv_logz";
    bool regression = !d.contains("bins") || d["bins"].is_null();
    if (regression) {
        if (n_logits != 4)
            throw Error(where + ": a regression model ('bins': null) has 4 orientation outputs, the network has " +
                        std::to_string(n_logits));
        return dec;
    }
    if (!d.contains("bin_quaternions") || !d["bin_quaternions"].is_array() || d["bin_quaternions"].size() != n_logits)
        throw Error(where + ": 'bin_quaternions' must list one quaternion per orientation output (" +
                    std::to_string(n_logits) + ")");
    for (const auto& q : d["bin_quaternions"]) {
        if (!finite_numbers(q, 4)) throw Error(where + ": 'bin_quaternions' holds a value that is not 4 finite numbers: " + repr(q));
        std::array<double, 4> h;
        for (int i = 0; i < 4; i++) h[i] = q[i].get<double>();
        double n = std::sqrt(h[0] * h[0] + h[1] * h[1] + h[2] * h[2] + h[3] * h[3]);
        if (std::fabs(n - 1.0) > 1e-6) throw Error(where + ": 'bin_quaternions' holds a non-unit quaternion " + repr(q));
        dec.bins.push_back(h);
    }
    return dec;
}

// ------------------------------------------------------------------------------------------------ images

static uint32_t be32(const unsigned char* p) { return (uint32_t(p[0]) << 24) | (uint32_t(p[1]) << 16) | (uint32_t(p[2]) << 8) | p[3]; }
static uint32_t le32(const unsigned char* p) { return uint32_t(p[0]) | (uint32_t(p[1]) << 8) | (uint32_t(p[2]) << 16) | (uint32_t(p[3]) << 24); }

// (format, width, height) from the header, as run.py's _header_size: JPEG's first SOF, PNG's IHDR, BMP's info header.
static void header_size(const std::string& data, const std::string& path, std::string& fmt, long long& w, long long& h) {
    const unsigned char* p = reinterpret_cast<const unsigned char*>(data.data());
    size_t n = data.size();
    if (n >= 3 && p[0] == 0xFF && p[1] == 0xD8 && p[2] == 0xFF) {
        fmt = "JPEG";
        size_t i = 2;
        for (;;) {
            if (i >= n) throw Error(path + ": truncated JPEG header (no frame header before the end of the file)");
            if (p[i] != 0xFF) throw Error(path + ": malformed JPEG header (expected a marker)");
            unsigned m = 0xFF;
            while (m == 0xFF) {
                if (++i >= n) throw Error(path + ": truncated JPEG header");
                m = p[i];
            }
            i++;
            if (m == 0x01 || (m >= 0xD0 && m <= 0xD8)) continue;
            if (m == 0xD9 || m == 0xDA) throw Error(path + ": malformed JPEG (no frame header before the image data)");
            if (i + 2 > n) throw Error(path + ": truncated JPEG segment");
            size_t len = (size_t(p[i]) << 8) | p[i + 1];
            if (len < 2) throw Error(path + ": malformed JPEG segment length " + std::to_string(len));
            bool sof = m >= 0xC0 && m <= 0xCF && m != 0xC4 && m != 0xC8 && m != 0xCC;
            if (sof) {
                if (i + 7 > n) throw Error(path + ": truncated JPEG frame header");
                h = (static_cast<long long>(p[i + 3]) << 8) | p[i + 4];
                w = (static_cast<long long>(p[i + 5]) << 8) | p[i + 6];
                if (h == 0) throw Error(path + ": JPEG frame header without a height (DNL) is not supported");
                return;
            }
            i += len;
        }
    }
    static const unsigned char png_sig[8] = {0x89, 'P', 'N', 'G', '\r', '\n', 0x1A, '\n'};
    if (n >= 8 && std::memcmp(p, png_sig, 8) == 0) {
        fmt = "PNG";
        if (n < 24 || std::memcmp(p + 12, "IHDR", 4) != 0) throw Error(path + ": malformed PNG (no IHDR chunk first)");
        w = be32(p + 16);
        h = be32(p + 20);
        return;
    }
    if (n >= 26 && p[0] == 'B' && p[1] == 'M') {
        fmt = "BMP";
        uint32_t dib = le32(p + 14);
        if (dib == 12) {
            w = p[18] | (p[19] << 8);
            h = p[20] | (p[21] << 8);
        } else if (dib >= 40) {
            w = std::llabs(static_cast<int32_t>(le32(p + 18)));
            h = std::llabs(static_cast<int32_t>(le32(p + 22)));
        } else {
            throw Error(path + ": malformed BMP (info header of " + std::to_string(dib) + " bytes)");
        }
        return;
    }
    throw Error(path + ": not a readable image (not a JPEG, PNG or BMP file)");
}

Image decode_image(const std::string& path, bool grayscale) {
    struct stat st;
    if (stat(path.c_str(), &st) != 0) throw Error(path + ": " + std::strerror(errno));
    if (st.st_size == 0) throw Error(path + ": empty image file");
    std::string data = read_file(path, MAX_IMAGE_BYTES, "an image");
    if (data.empty()) throw Error(path + ": empty image file");
    const unsigned char* p = reinterpret_cast<const unsigned char*>(data.data());
    bool jpeg = data.size() >= 3 && p[0] == 0xFF && p[1] == 0xD8 && p[2] == 0xFF;
    bool png = data.size() >= 8 && std::memcmp(p, "\x89PNG\r\n\x1a\n", 8) == 0;
    if (jpeg) {  // must end with EOI (trailing zero padding tolerated)
        size_t end = data.find_last_not_of('\0');
        if (end == std::string::npos || end < 1 || p[end] != 0xD9 || p[end - 1] != 0xFF)
            throw Error(path + ": truncated JPEG (no end-of-image marker)");
    } else if (png) {
        size_t from = data.size() >= 12 ? data.size() - 12 : 0;
        if (data.find("IEND", from) == std::string::npos) throw Error(path + ": truncated PNG (no IEND chunk)");
    }
    std::string fmt;
    long long w = 0, h = 0;
    header_size(data, path, fmt, w, h);
    if (w * h > MAX_IMAGE_PIXELS)
        throw Error(path + ": " + fmt + " image of " + std::to_string(w) + " x " + std::to_string(h) + " = " +
                    std::to_string(w * h) + " pixels, more than the " + std::to_string(MAX_IMAGE_PIXELS) +
                    " an image may have (it would be decoded in full before anything could refuse it)");
    if (std::min(w, h) < MIN_IMAGE_SIDE)
        throw Error(path + ": " + fmt + " image of " + std::to_string(w) + " x " + std::to_string(h) +
                    " pixels, a side below the minimum of " + std::to_string(MIN_IMAGE_SIDE) + " (too small to show the target)");
    // A grey JPEG model input is the decoder's luminance plane (stb_image decodes only Y when asked for one
    // channel, as libjpeg does for OpenCV's IMREAD_GRAYSCALE); other formats are decoded as stored and converted below.
    int want = grayscale ? (jpeg ? 1 : 0) : 3;
    int iw = 0, ih = 0, ic = 0;
    unsigned char* px = stbi_load_from_memory(p, static_cast<int>(data.size()), &iw, &ih, &ic, want);
    if (!px || iw != w || ih != h) {
        if (px) stbi_image_free(px);
        throw Error(path + ": not a readable image (the decoder could not read it)");
    }
    int c = want ? want : ic;
    Image img;
    img.width = iw;
    img.height = ih;
    img.channels = grayscale ? 1 : 3;
    img.pixels.resize(size_t(iw) * ih * img.channels);
    const size_t npx = size_t(iw) * ih;
    if (!grayscale || c == 1) {
        std::memcpy(img.pixels.data(), px, img.pixels.size());
    } else if (c == 2) {  // grey + alpha: OpenCV drops the alpha
        for (size_t i = 0; i < npx; i++) img.pixels[i] = px[2 * i];
    } else {
        // colour -> grey as OpenCV's decoders do it: libpng's rgb_to_gray with (0.299, 0.587) in 15-bit fixed point
        // for PNG, cvtColor's BGR2GRAY (14-bit) for BMP.
        for (size_t i = 0; i < npx; i++) {
            unsigned r = px[c * i], g = px[c * i + 1], b = px[c * i + 2];
            img.pixels[i] = png ? static_cast<unsigned char>((r * 9798 + g * 19235 + b * 3735 + 16384) >> 15)
                                : static_cast<unsigned char>((r * 4899 + g * 9617 + b * 1868 + 8192) >> 14);
        }
    }
    stbi_image_free(px);
    return img;
}

// ------------------------------------------------------------------------------------------------ resize: Pillow

// Pillow's BILINEAR weights for one axis, as data/pil_resize.py's bilinear_coeffs (float64, same operation order).
static void pil_coeffs(int in_size, int out_size, std::vector<int>& index, std::vector<double>& weight, int& ksize) {
    const double scale = double(in_size) / out_size;
    const double filterscale = std::max(scale, 1.0);
    const double support = 1.0 * filterscale;
    ksize = int(std::ceil(support)) * 2 + 1;
    index.assign(size_t(out_size) * ksize, 0);
    weight.assign(size_t(out_size) * ksize, 0.0);
    for (int i = 0; i < out_size; i++) {
        const double center = (double(i) + 0.5) * scale;
        long long xmin = std::max<long long>(static_cast<long long>(std::trunc(center - support + 0.5)), 0);
        long long xmax = std::min<long long>(static_cast<long long>(std::trunc(center + support + 0.5)), in_size);
        long long count = xmax - xmin;
        double* w = &weight[size_t(i) * ksize];
        int* idx = &index[size_t(i) * ksize];
        double ww = 0.0;
        for (int t = 0; t < ksize; t++) {
            long long pos = xmin + t;
            double arg = ((double(pos) - center) + 0.5) * (1.0 / filterscale);
            double v = std::fabs(arg) < 1.0 ? 1.0 - std::fabs(arg) : 0.0;
            if (t >= count) v = 0.0;
            w[t] = v;
            ww += v;
            idx[t] = static_cast<int>(std::min<long long>(pos, in_size - 1));
        }
        if (ww != 0.0)
            for (int t = 0; t < ksize; t++) w[t] /= ww;
    }
}

static int32_t pil_fixed(double w) {
    double s = w * double(1 << 22);
    return static_cast<int32_t>(std::trunc(s < 0 ? s - 0.5 : s + 0.5));
}

// One 8-bit pass along rows (axis 0) or columns (axis 1) of an interleaved (h, w, c) image.
static std::vector<unsigned char> pil_pass(const std::vector<unsigned char>& src, int h, int w, int c,
                                           const std::vector<int>& index, const std::vector<double>& weight, int ksize,
                                           int out_len, int axis) {
    std::vector<int32_t> k(weight.size());
    for (size_t i = 0; i < weight.size(); i++) k[i] = pil_fixed(weight[i]);
    const int oh = axis == 0 ? out_len : h, ow = axis == 1 ? out_len : w;
    std::vector<unsigned char> dst(size_t(oh) * ow * c);
    for (int y = 0; y < oh; y++)
        for (int x = 0; x < ow; x++)
            for (int ch = 0; ch < c; ch++) {
                const int o = axis == 0 ? y : x;
                int32_t acc = 1 << 21;
                for (int t = 0; t < ksize; t++) {
                    int s = index[size_t(o) * ksize + t];
                    int sy = axis == 0 ? s : y, sx = axis == 1 ? s : x;
                    acc += int32_t(src[(size_t(sy) * w + sx) * c + ch]) * k[size_t(o) * ksize + t];
                }
                int v = acc >> 22;
                dst[(size_t(y) * ow + x) * c + ch] = static_cast<unsigned char>(std::min(255, std::max(0, v)));
            }
    return dst;
}

Image pil_resize(const Image& img, int out_w, int out_h) {
    const int in_w = img.width, in_h = img.height, c = img.channels;
    if (in_w == out_w && in_h == out_h) return img;
    const int shrink_h = in_h - out_h;
    const bool horizontal_first = !(shrink_h > 0 && shrink_h > (in_w - out_w) * 2);  // Pillow >= 13.0's order
    std::vector<unsigned char> cur = img.pixels;
    int h = in_h, w = in_w;
    std::vector<int> idx;
    std::vector<double> wt;
    int ks = 0;
    if (horizontal_first) {
        std::vector<int> vidx;
        std::vector<double> vwt;
        int vks = 0, first = 0;
        if (out_h != in_h) {
            pil_coeffs(in_h, out_h, vidx, vwt, vks);
            first = vidx[0];
            int last = *std::max_element(vidx.begin(), vidx.end()) + 1;
            cur = std::vector<unsigned char>(cur.begin() + size_t(first) * w * c, cur.begin() + size_t(last) * w * c);
            h = last - first;
            for (auto& v : vidx) v -= first;
        }
        if (out_w != in_w) {
            pil_coeffs(in_w, out_w, idx, wt, ks);
            cur = pil_pass(cur, h, w, c, idx, wt, ks, out_w, 1);
            w = out_w;
        }
        if (out_h != in_h) {
            cur = pil_pass(cur, h, w, c, vidx, vwt, vks, out_h, 0);
            h = out_h;
        }
    } else {
        if (out_h != in_h) {
            pil_coeffs(in_h, out_h, idx, wt, ks);
            cur = pil_pass(cur, h, w, c, idx, wt, ks, out_h, 0);
            h = out_h;
        }
        if (out_w != in_w) {
            pil_coeffs(in_w, out_w, idx, wt, ks);
            cur = pil_pass(cur, h, w, c, idx, wt, ks, out_w, 1);
            w = out_w;
        }
    }
    Image out{out_w, out_h, c, std::move(cur)};
    return out;
}

// ------------------------------------------------------------------------------------------------ resize: OpenCV

static unsigned char sat_u8(float v) {  // saturate_cast<uchar>(float): round half to even, clamp
    long r = std::lrintf(v);
    return static_cast<unsigned char>(std::min<long>(255, std::max<long>(0, r)));
}

struct AreaTab {
    int di, si;
    float alpha;
};

static std::vector<AreaTab> area_tab(int ssize, int dsize, int cn, double scale) {
    std::vector<AreaTab> tab;
    for (int dx = 0; dx < dsize; dx++) {
        double fsx1 = dx * scale, fsx2 = fsx1 + scale;
        double cell = std::min(scale, ssize - fsx1);
        int sx1 = static_cast<int>(std::ceil(fsx1)), sx2 = static_cast<int>(std::floor(fsx2));
        sx2 = std::min(sx2, ssize - 1);
        sx1 = std::min(sx1, sx2);
        if (sx1 - fsx1 > 1e-3) tab.push_back({dx * cn, (sx1 - 1) * cn, static_cast<float>((sx1 - fsx1) / cell)});
        for (int sx = sx1; sx < sx2; sx++) tab.push_back({dx * cn, sx * cn, static_cast<float>(1.0 / cell)});
        if (fsx2 - sx2 > 1e-3)
            tab.push_back({dx * cn, sx2 * cn, static_cast<float>(std::min(std::min(fsx2 - sx2, 1.), cell) / cell)});
    }
    return tab;
}

// OpenCV's resizeArea_ (float weights and sums) for non-integer shrink factors.
static Image cv_area_general(const Image& img, int dw, int dh) {
    const int cn = img.channels, sw = img.width;
    const double sx = double(img.width) / dw, sy = double(img.height) / dh;
    std::vector<AreaTab> xt = area_tab(img.width, dw, cn, sx), yt = area_tab(img.height, dh, 1, sy);
    Image out{dw, dh, cn, std::vector<unsigned char>(size_t(dw) * dh * cn)};
    const int W = dw * cn;
    std::vector<float> buf(W), sum(W, 0.f);
    int prev = yt.empty() ? 0 : yt[0].di;
    for (const auto& y : yt) {
        const float beta = y.alpha;
        const unsigned char* S = &img.pixels[size_t(y.si) * sw * cn];
        std::fill(buf.begin(), buf.end(), 0.f);
        for (const auto& x : xt)
            for (int c = 0; c < cn; c++) buf[x.di + c] = buf[x.di + c] + S[x.si + c] * x.alpha;
        if (y.di != prev) {
            unsigned char* D = &out.pixels[size_t(prev) * W];
            for (int i = 0; i < W; i++) {
                D[i] = sat_u8(sum[i]);
                sum[i] = beta * buf[i];
            }
            prev = y.di;
        } else {
            for (int i = 0; i < W; i++) sum[i] = sum[i] + beta * buf[i];
        }
    }
    unsigned char* D = &out.pixels[size_t(prev) * W];
    for (int i = 0; i < W; i++) D[i] = sat_u8(sum[i]);
    return out;
}

// OpenCV's fixed-point bilinear (resizeGeneric_ with HResizeLinear / VResizeLinear on 8-bit), also its "area" mode
// for a shrink on one axis only. The vertical pass uses the SIMD kernels' rounding ((b * (s >> 4)) >> 16, + 2 >> 2).
static Image cv_linear(const Image& img, int dw, int dh, bool area_mode) {
    const int cn = img.channels, sw = img.width, sh = img.height;
    const double scale_x = double(sw) / dw, scale_y = double(sh) / dh;
    const double inv_x = double(dw) / sw, inv_y = double(dh) / sh;
    std::vector<int> xofs(dw);
    std::vector<int16_t> ax(size_t(dw) * 2);
    for (int dx = 0; dx < dw; dx++) {
        float fx;
        int sx;
        if (!area_mode) {
            fx = static_cast<float>((dx + 0.5) * scale_x - 0.5);
            sx = static_cast<int>(std::floor(fx));
            fx -= sx;
        } else {
            sx = static_cast<int>(std::floor(dx * scale_x));
            fx = static_cast<float>((dx + 1) - (sx + 1) * inv_x);
            fx = fx <= 0 ? 0.f : fx - std::floor(fx);
        }
        if (sx < 0) fx = 0, sx = 0;
        if (sx >= sw - 1) fx = 0, sx = sw - 1;
        xofs[dx] = sx;
        float c0 = 1.f - fx, c1 = fx;
        ax[2 * dx] = static_cast<int16_t>(std::lrintf(c0 * 2048));
        ax[2 * dx + 1] = static_cast<int16_t>(std::lrintf(c1 * 2048));
    }
    Image out{dw, dh, cn, std::vector<unsigned char>(size_t(dw) * dh * cn)};
    std::vector<int> row0(size_t(dw) * cn), row1(size_t(dw) * cn);
    auto hrow = [&](int sy, std::vector<int>& r) {
        const unsigned char* S = &img.pixels[size_t(sy) * sw * cn];
        for (int dx = 0; dx < dw; dx++)
            for (int c = 0; c < cn; c++) {
                int sx = xofs[dx];
                int a = S[sx * cn + c] * ax[2 * dx];
                if (sx + 1 < sw) a += S[(sx + 1) * cn + c] * ax[2 * dx + 1];
                r[size_t(dx) * cn + c] = a;
            }
    };
    for (int dy = 0; dy < dh; dy++) {
        float fy;
        int sy;
        if (!area_mode) {
            fy = static_cast<float>((dy + 0.5) * scale_y - 0.5);
            sy = static_cast<int>(std::floor(fy));
            fy -= sy;
        } else {
            sy = static_cast<int>(std::floor(dy * scale_y));
            fy = static_cast<float>((dy + 1) - (sy + 1) * inv_y);
            fy = fy <= 0 ? 0.f : fy - std::floor(fy);
        }
        int b0 = static_cast<int16_t>(std::lrintf((1.f - fy) * 2048)), b1 = static_cast<int16_t>(std::lrintf(fy * 2048));
        hrow(std::min(std::max(sy, 0), sh - 1), row0);
        hrow(std::min(std::max(sy + 1, 0), sh - 1), row1);
        unsigned char* D = &out.pixels[size_t(dy) * dw * cn];
        for (size_t i = 0; i < row0.size(); i++) {
            int v = (((b0 * (row0[i] >> 4)) >> 16) + ((b1 * (row1[i] >> 4)) >> 16) + 2) >> 2;
            D[i] = static_cast<unsigned char>(std::min(255, std::max(0, v)));
        }
    }
    return out;
}

Image cv_resize(const Image& img, int dw, int dh, bool area) {
    if (img.width == dw && img.height == dh) return img;
    const double scale_x = double(img.width) / dw, scale_y = double(img.height) / dh;
    const int ix = static_cast<int>(std::lround(scale_x)), iy = static_cast<int>(std::lround(scale_y));
    const bool fast = std::fabs(scale_x - ix) < 2.220446049250313e-16 && std::fabs(scale_y - iy) < 2.220446049250313e-16;
    if (!area && fast && ix == 2 && iy == 2) area = true;  // OpenCV: 2x2 linear is the area average
    if (area && scale_x >= 1 && scale_y >= 1) {
        if (!fast) return cv_area_general(img, dw, dh);
        const int cn = img.channels;
        Image out{dw, dh, cn, std::vector<unsigned char>(size_t(dw) * dh * cn)};
        const float scale = 1.f / (ix * iy);
        for (int dy = 0; dy < dh; dy++)
            for (int dx = 0; dx < dw; dx++)
                for (int c = 0; c < cn; c++) {
                    int sum = 0;
                    for (int sy = 0; sy < iy; sy++)
                        for (int sx = 0; sx < ix; sx++)
                            sum += img.pixels[(size_t(dy * iy + sy) * img.width + dx * ix + sx) * cn + c];
                    unsigned char v = (ix == 2 && iy == 2) ? static_cast<unsigned char>((sum + 2) >> 2)
                                                           : sat_u8(static_cast<float>(sum) * scale);
                    out.pixels[(size_t(dy) * dw + dx) * cn + c] = v;
                }
        return out;
    }
    return cv_linear(img, dw, dh, area);
}

// The network input: resized as preprocess.json says, grey replicated to 3 channels, (x / 255 - mean) / std, CHW.
// The float operations are run.py's, in float32 and in its order (this file is built with -ffp-contract=off).
std::vector<float> preprocess(const Image& img, const Preprocess& pre) {
    Image r;
    if (pre.pil_bilinear)
        r = pil_resize(img, pre.width, pre.height);
    else
        r = cv_resize(img, pre.width, pre.height, img.width > pre.width);  // run.py: INTER_AREA when the width shrinks
    const size_t plane = size_t(pre.width) * pre.height;
    std::vector<float> x(3 * plane);
    const float k = static_cast<float>(1.0 / 255.0);
    for (int c = 0; c < 3; c++) {
        const int src_c = r.channels == 1 ? 0 : c;
        for (size_t i = 0; i < plane; i++) {
            float v = static_cast<float>(r.pixels[i * r.channels + src_c]);
            v = pre.pil_bilinear ? v / 255.0f : v * k;
            x[c * plane + i] = (v - pre.mean[c]) / pre.std[c];
        }
    }
    return x;
}

// ------------------------------------------------------------------------------------------------ pose decoding

// The unit eigenvector of the largest eigenvalue of a symmetric 4x4 matrix (cyclic Jacobi rotations, double).
std::array<double, 4> top_eigenvector(std::array<std::array<double, 4>, 4> a) {
    std::array<std::array<double, 4>, 4> v{};
    for (int i = 0; i < 4; i++) v[i][i] = 1.0;
    for (int sweep = 0; sweep < 100; sweep++) {
        double off = 0;
        for (int p = 0; p < 4; p++)
            for (int q = p + 1; q < 4; q++) off += a[p][q] * a[p][q];
        if (off < 1e-300) break;
        for (int p = 0; p < 4; p++)
            for (int q = p + 1; q < 4; q++) {
                if (std::fabs(a[p][q]) < 1e-300) continue;
                double theta = (a[q][q] - a[p][p]) / (2 * a[p][q]);
                double t = (theta >= 0 ? 1.0 : -1.0) / (std::fabs(theta) + std::sqrt(theta * theta + 1));
                double c = 1 / std::sqrt(t * t + 1), s = t * c;
                for (int k = 0; k < 4; k++) {  // A <- A J
                    double akp = a[k][p], akq = a[k][q];
                    a[k][p] = c * akp - s * akq;
                    a[k][q] = s * akp + c * akq;
                }
                for (int k = 0; k < 4; k++) {  // A <- J^T A
                    double apk = a[p][k], aqk = a[q][k];
                    a[p][k] = c * apk - s * aqk;
                    a[q][k] = s * apk + c * aqk;
                }
                for (int k = 0; k < 4; k++) {
                    double vkp = v[k][p], vkq = v[k][q];
                    v[k][p] = c * vkp - s * vkq;
                    v[k][q] = s * vkp + c * vkq;
                }
            }
    }
    int best = 0;
    for (int i = 1; i < 4; i++)
        if (a[i][i] > a[best][best]) best = i;
    std::array<double, 4> q{v[0][best], v[1][best], v[2][best], v[3][best]};
    double n = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    for (auto& x : q) x /= n;
    return q;
}

Pose decode_pose(const std::vector<float>& pos, const std::vector<float>& ori, const Decoding& dec) {
    Pose out;
    std::array<double, 4> q{};
    if (dec.bins.empty()) {
        double n = 0;
        for (int i = 0; i < 4; i++) n += double(ori[i]) * ori[i];
        n = std::max(std::sqrt(n), 1e-12);
        for (int i = 0; i < 4; i++) q[i] = ori[i] / n;
    } else {
        double mx = -INFINITY;
        for (float v : ori) mx = std::max(mx, double(v));
        std::vector<double> w(ori.size());
        double z = 0;
        for (size_t k = 0; k < ori.size(); k++) z += (w[k] = std::exp(double(ori[k]) - mx));
        std::array<std::array<double, 4>, 4> m{};
        for (size_t k = 0; k < ori.size(); k++) {
            const auto& h = dec.bins[k];
            const double wk = w[k] / z;
            for (int i = 0; i < 4; i++)
                for (int j = 0; j < 4; j++) m[i][j] += wk * h[i] * h[j];
        }
        q = top_eigenvector(m);
    }
    if (q[0] < 0)
        for (auto& x : q) x = -x;
    for (int i = 0; i < 4; i++) out.q[i] = static_cast<float>(q[i]);  // the float model's outputs are float32
    if (dec.uv_logz) {
        float zz = std::exp(std::min(6.0f, std::max(-5.0f, pos[2])));
        out.t = {pos[0] * zz, pos[1] * zz, zz};
    } else {
        out.t = {pos[0], pos[1], pos[2]};
    }
    return out;
}

// ------------------------------------------------------------------------------------------------ model

static void atomic_write(const std::string& path, const std::string& data);

struct Model {
    ncnn::Net net;
    std::string param, weights;  // the verified bytes: ncnn keeps pointers into the weights
    std::string in_blob, pos_blob, ori_blob;
    int c = 3, h = 0, w = 0;
    size_t pos_len = 3, ori_len = 0;
};

static void open_model(Model& mdl, const Bundle& b, const Preprocess& pre, int threads) {
    const std::string cfg_name = b.manifest["backend_config"].get<std::string>();
    const std::string where = join(b.dir, cfg_name);
    json cfg = parse_json(b.files.at(cfg_name), where, "backend configuration");
    if (!cfg.contains("format") || cfg["format"] != "murso-edge-ncnn")
        throw Error(where + ": format " + (cfg.contains("format") ? repr(cfg["format"]) : "None") + " is not 'murso-edge-ncnn'");
    if (!cfg.contains("format_version") || cfg["format_version"] != 1)
        throw Error(where + ": format_version " + (cfg.contains("format_version") ? repr(cfg["format_version"]) : "None") +
                    " is not one this murso-run reads (1)");
    auto blob = [&](const json& parent, const char* key, const char* field) -> std::string {
        if (!parent.is_object() || !parent.contains(key) || !parent[key].is_object() || !parent[key].contains("blob") ||
            !parent[key]["blob"].is_string() || parent[key]["blob"].get<std::string>().empty())
            throw Error(where + ": '" + field + "' must name a blob of the network");
        return parent[key]["blob"].get<std::string>();
    };
    mdl.in_blob = blob(cfg, "input", "input.blob");
    const json outs = cfg.contains("outputs") ? cfg["outputs"] : json();
    mdl.pos_blob = blob(outs, "position", "outputs.position.blob");
    mdl.ori_blob = blob(outs, "orientation", "outputs.orientation.blob");
    const json& shape = cfg["input"].contains("shape_chw") ? cfg["input"]["shape_chw"] : json();
    if (!shape.is_array() || shape.size() != 3 || !is_int(shape[0]) || !is_int(shape[1]) || !is_int(shape[2]) ||
        shape[0] != 3 || shape[1] != pre.height || shape[2] != pre.width)
        throw Error(where + ": 'input.shape_chw' " + repr(shape) + " is not [3, " + std::to_string(pre.height) + ", " +
                    std::to_string(pre.width) + "] (preprocess.json's input size)");
    for (const char* k : {"position", "orientation"}) {
        const json& o = outs[k];
        if (!o.contains("length") || !is_int(o["length"]) || o["length"].get<long long>() < 1 ||
            o["length"].get<long long>() > 1000000)
            throw Error(where + ": 'outputs." + k + ".length' must be a positive integer");
    }
    mdl.pos_len = outs["position"]["length"].get<size_t>();
    mdl.ori_len = outs["orientation"]["length"].get<size_t>();
    if (mdl.pos_len != 3) throw Error(where + ": 'outputs.position.length' must be 3");
    mdl.net.opt.use_vulkan_compute = false;
    // The options the parity was measured with (fp16 storage would change the numbers); ncnn.json may only turn
    // int8 inference off, never fp16 on.
    mdl.net.opt.use_fp16_packed = false;
    mdl.net.opt.use_fp16_storage = false;
    mdl.net.opt.use_fp16_arithmetic = false;
    mdl.net.opt.use_bf16_storage = false;
    mdl.net.opt.use_bf16_packed = false;
    mdl.net.opt.use_int8_inference = true;
    if (cfg.contains("options") && cfg["options"].is_object()) {
        for (auto it = cfg["options"].begin(); it != cfg["options"].end(); ++it) {
            if (!it.value().is_boolean()) throw Error(where + ": 'options." + it.key() + "' must be true or false");
            const bool v = it.value().get<bool>();
            if (it.key() == "use_int8_inference")
                mdl.net.opt.use_int8_inference = v;
            else if (v && it.key().find("16") != std::string::npos)
                throw Error(where + ": 'options." + it.key() + "': true is not supported (murso-run runs fp32/int8 only)");
        }
    }
#if defined(__x86_64__) || defined(__i386__)
    // ncnn's packed (SSE/AVX) int8 depthwise kernels dequantize with an approximate reciprocal (_mm_rcp_ps, 12 bits:
    // up to 4e-4 relative error per channel), its ARM kernels with a true division; unpacked, x86 divides too. The
    // x86 build is the host's reference of the board's numbers, so it gives up the packed layout for them.
    mdl.net.opt.use_packing_layout = std::getenv("MURSO_RUN_X86_PACKED") != nullptr;
#endif
    mdl.net.opt.num_threads = threads;
    mdl.net.opt.openmp_blocktime = 0;
    mdl.param = b.files.at(b.manifest["model"].get<std::string>());
    mdl.weights = b.files.at(b.manifest["weights"].get<std::string>());
    const std::string pname = join(b.dir, b.manifest["model"].get<std::string>());
    if (mdl.param.find('\0') != std::string::npos) throw Error(pname + ": not an ncnn param file (binary data)");
    if (mdl.net.load_param_mem(mdl.param.c_str()) != 0)
        throw Error(pname + ": ncnn cannot load the network description (a layer this murso-run was built without, "
                            "or not an ncnn .param file)");
    const std::string bname = join(b.dir, b.manifest["weights"].get<std::string>());
    // load_model(const unsigned char*) references the buffer in place; std::string's storage is malloc-aligned.
    size_t used = mdl.net.load_model(reinterpret_cast<const unsigned char*>(mdl.weights.data()));
    if (used == 0 || used > mdl.weights.size())
        throw Error(bname + ": ncnn cannot load the weights (" + std::to_string(used) + " of " +
                    std::to_string(mdl.weights.size()) + " bytes read)");
    if (used != mdl.weights.size())
        throw Error(bname + ": the network reads " + std::to_string(used) + " of its " + std::to_string(mdl.weights.size()) +
                    " bytes (weights of another network)");
    auto has_blob = [&](const std::string& name, bool input) {
        const auto& names = input ? mdl.net.input_names() : mdl.net.output_names();
        for (const char* n : names)
            if (name == n) return true;
        return false;
    };
    if (!has_blob(mdl.in_blob, true)) throw Error(where + ": the network has no input blob '" + mdl.in_blob + "'");
    for (const auto* n : {&mdl.pos_blob, &mdl.ori_blob})
        if (!has_blob(*n, false)) throw Error(where + ": the network has no output blob '" + *n + "'");
    mdl.c = 3;
    mdl.h = pre.height;
    mdl.w = pre.width;
}

static void infer(Model& mdl, const std::vector<float>& x, std::vector<float>& pos, std::vector<float>& ori,
                  const std::string& path) {
    ncnn::Mat in(mdl.w, mdl.h, mdl.c);
    const size_t plane = size_t(mdl.w) * mdl.h;
    for (int c = 0; c < mdl.c; c++) std::memcpy(in.channel(c).data, &x[c * plane], plane * sizeof(float));
    ncnn::Extractor ex = mdl.net.create_extractor();
    ex.input(mdl.in_blob.c_str(), in);
    ncnn::Mat p, o;
    if (ex.extract(mdl.pos_blob.c_str(), p) != 0 || ex.extract(mdl.ori_blob.c_str(), o) != 0)
        throw Error(path + ": inference failed (ncnn could not compute the outputs)");
    auto flat = [&](const ncnn::Mat& m, size_t want, std::vector<float>& out) {
        ncnn::Mat u = m;
        if (u.elempack != 1) ncnn::convert_packing(m, u, 1, mdl.net.opt);
        const size_t n = size_t(u.w) * u.h * u.d * u.c;
        if (n != want || u.elemsize != 4)
            throw Error(path + ": the network produced " + std::to_string(n) + " values for an output of " +
                        std::to_string(want) + " (ncnn.json)");
        ncnn::Mat f = u.reshape(int(n));  // drops the per-channel alignment of a 3-D blob
        out.assign(static_cast<const float*>(f.data), static_cast<const float*>(f.data) + n);
    };
    flat(p, mdl.pos_len, pos);
    flat(o, mdl.ori_len, ori);
    // Diagnostic (comparing ISAs layer by layer): MURSO_RUN_DUMP_DIR=D MURSO_RUN_DUMP="1 2 3" writes those blobs of
    // the first image to D/<blob>.f32 (elempack 1, channel alignment dropped).
    static bool dumped = false;
    const char* dump_dir = std::getenv("MURSO_RUN_DUMP_DIR");
    const char* dump = std::getenv("MURSO_RUN_DUMP");
    if (!dumped && dump_dir && dump) {
        dumped = true;
        ncnn::Extractor dx = mdl.net.create_extractor();
        dx.set_light_mode(false);  // keep the intermediate blobs
        dx.input(mdl.in_blob.c_str(), in);
        std::string names = dump, name;
        for (size_t i = 0; i <= names.size(); i++) {
            if (i < names.size() && names[i] != ' ') {
                name += names[i];
                continue;
            }
            if (name.empty()) continue;
            ncnn::Mat m;
            if (dx.extract(name.c_str(), m) == 0) {
                ncnn::Mat u = m;
                if (u.elempack != 1) ncnn::convert_packing(m, u, 1, mdl.net.opt);
                ncnn::Mat f = u.reshape(u.w * u.h * u.d * u.c);
                std::string bytes(static_cast<const char*>(f.data), size_t(f.w) * 4);
                atomic_write(join(dump_dir, name + ".f32"), bytes);
            }
            name.clear();
        }
    }
    for (float v : pos)
        if (!std::isfinite(v)) throw Error(path + ": the model produced a non-finite position");
    for (float v : ori)
        if (!std::isfinite(v)) throw Error(path + ": the model produced a non-finite orientation output");
}

// ------------------------------------------------------------------------------------------------ outputs

static volatile sig_atomic_t g_signal = 0;
static char g_tmp[4096] = {0};

static void on_signal(int sig) {
    if (g_tmp[0]) unlink(g_tmp);
    const char* msg = sig == SIGTERM ? "murso-run: interrupted (SIGTERM)\n" : "murso-run: interrupted\n";
    ssize_t r = write(2, msg, std::strlen(msg));
    (void)r;
    _exit(sig == SIGTERM ? 143 : 130);
}

static std::string realpath_of(const std::string& p) {
    // os.path.realpath: resolve what exists, keep the rest (the output usually does not exist yet)
    char buf[PATH_MAX];
    if (realpath(p.c_str(), buf)) return buf;
    size_t slash = p.find_last_of('/');
    std::string dir = slash == std::string::npos ? "." : (slash == 0 ? "/" : p.substr(0, slash));
    std::string base = slash == std::string::npos ? p : p.substr(slash + 1);
    if (realpath(dir.c_str(), buf)) return join(buf, base);
    return p;
}

std::string csv_field(const std::string& s) {  // Python's csv.writer, QUOTE_MINIMAL
    if (s.find_first_of(",\"\r\n") == std::string::npos) return s;
    std::string q = "\"";
    for (char c : s) q += c == '"' ? std::string("\"\"") : std::string(1, c);
    return q + "\"";
}

std::string csv_row(const std::string& name, const Pose& p) {
    char buf[256];
    std::snprintf(buf, sizeof buf, ",%.8f,%.8f,%.8f,%.8f,%.6f,%.6f,%.6f\r\n", double(p.q[0]), double(p.q[1]),
                  double(p.q[2]), double(p.q[3]), double(p.t[0]), double(p.t[1]), double(p.t[2]));
    return csv_field(name) + buf;
}

static void check_output(const std::string& what, const std::string& out, const std::vector<std::pair<std::string, std::string>>& inputs,
                         const std::string& bundle) {
    const std::string real = realpath_of(out);
    struct stat so;
    const bool exists = stat(out.c_str(), &so) == 0;
    for (const auto& in : inputs) {
        struct stat si;
        bool same = realpath_of(in.second) == real;
        if (!same && exists && stat(in.second.c_str(), &si) == 0) same = si.st_dev == so.st_dev && si.st_ino == so.st_ino;
        if (same) throw Error(out + ": " + what + " would overwrite the input " + in.first + " " + in.second + "; choose another file");
    }
    if (exists && S_ISDIR(so.st_mode)) throw Error(out + ": " + what + " is an existing folder; give a file name");
    const std::string breal = realpath_of(bundle);
    if (real.rfind(breal + "/", 0) == 0)
        throw Error(out + ": " + what + " lies inside the bundle folder, where an unlisted file makes murso-run refuse "
                                        "the bundle; write it elsewhere");
    // run.py creates missing parent folders; a parent (or ancestor) that is a file is refused
    for (size_t i = real.find('/', 1); i != std::string::npos; i = real.find('/', i + 1)) {
        const std::string up = real.substr(0, i);
        struct stat su;
        if (stat(up.c_str(), &su) == 0 && !S_ISDIR(su.st_mode)) throw Error(out + ": " + up + " is not a folder");
    }
}

static void make_parents(const std::string& path) {
    const std::string real = realpath_of(path);
    for (size_t i = real.find('/', 1); i != std::string::npos; i = real.find('/', i + 1)) {
        const std::string up = real.substr(0, i);
        if (mkdir(up.c_str(), 0777) != 0 && errno != EEXIST) throw Error(up + ": " + std::strerror(errno));
    }
}

static void atomic_write(const std::string& path, const std::string& data) {
    size_t slash = path.find_last_of('/');
    std::string dir = slash == std::string::npos ? "." : path.substr(0, slash + 1);
    std::string base = slash == std::string::npos ? path : path.substr(slash + 1);
    unsigned char rnd[4];
    randombytes_buf(rnd, sizeof rnd);
    std::string tmp = (slash == std::string::npos ? "" : dir) + "." + base + "." + std::to_string(getpid()) + "-" +
                      hex(rnd, 4) + ".murso-tmp";
    if (tmp.size() >= sizeof g_tmp) throw Error(path + ": path too long");
    std::memcpy(g_tmp, tmp.c_str(), tmp.size() + 1);
    int fd = open(tmp.c_str(), O_WRONLY | O_CREAT | O_EXCL | O_CLOEXEC, 0666);
    if (fd < 0) {
        g_tmp[0] = 0;
        throw Error(tmp + ": " + std::strerror(errno));
    }
    size_t off = 0;
    bool ok = true;
    while (off < data.size()) {
        ssize_t n = write(fd, data.data() + off, data.size() - off);
        if (n < 0 && errno == EINTR) continue;
        if (n <= 0) {
            ok = false;
            break;
        }
        off += size_t(n);
    }
    int e = errno;
    ok = ok && fsync(fd) == 0;
    if (!ok) e = errno;
    close(fd);
    if (!ok || rename(tmp.c_str(), path.c_str()) != 0) {
        if (ok) e = errno;
        unlink(tmp.c_str());
        g_tmp[0] = 0;
        throw Error(path + ": " + std::strerror(e));
    }
    g_tmp[0] = 0;
}

// ------------------------------------------------------------------------------------------------ running

static std::string lower(std::string s) {
    for (auto& c : s) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
    return s;
}

std::vector<std::string> list_images(const std::string& folder) {
    if (!is_dir(folder)) throw Error(folder + ": image folder not found");
    std::vector<std::string> out;
    for (const auto& n : list_dir(folder)) {
        size_t dot = n.find_last_of('.');
        if (dot == std::string::npos || dot == 0 || dot == n.size() - 1) continue;  // Path.suffix rules
        const std::string suf = lower(n.substr(dot));
        bool ok = false;
        for (const char* s : IMAGE_SUFFIXES) ok = ok || suf == s;
        if (ok && is_file(join(folder, n))) out.push_back(n);
    }
    if (out.empty()) throw Error(folder + ": no images (.jpg, .jpeg, .png, .bmp, .tif, .tiff)");
    return out;
}

static std::string self_exe() {
    char buf[PATH_MAX];
    ssize_t n = readlink("/proc/self/exe", buf, sizeof buf - 1);
    if (n <= 0) return "";
    buf[n] = 0;
    return buf;
}

struct Args {
    std::string bundle, images, out, timing, trust, digest;
    bool have_trust = false, have_digest = false, verify_only = false;
    int threads = 0;
};

static const char* USAGE =
    "usage: murso-run --bundle DIR (--images DIR --out CSV [--timing CSV] [--threads N] | --verify-only)\n"
    "                 [--trust KEY.pub] [--digest SHA256]\n"
    "Run a murso-edge ncnn bundle on a folder of images and write the Kelvins CSV (filename, qw, qx, qy, qz, x, y, z).\n";

static Args parse_args(int argc, char** argv) {
    Args a;
    for (int i = 1; i < argc; i++) {
        std::string k = argv[i];
        if (k == "--help" || k == "-h") {
            std::fputs(USAGE, stdout);
            std::exit(0);
        }
        if (k == "--verify-only") {
            a.verify_only = true;
            continue;
        }
        std::string v;
        size_t eq = k.find('=');
        if (k.rfind("--", 0) == 0 && eq != std::string::npos) {
            v = k.substr(eq + 1);
            k = k.substr(0, eq);
        } else if (i + 1 < argc) {
            v = argv[++i];
        } else {
            throw Error("argument " + k + ": expected one argument (see --help)");
        }
        if (k == "--bundle") a.bundle = v;
        else if (k == "--images") a.images = v;
        else if (k == "--out") a.out = v;
        else if (k == "--timing") a.timing = v;
        else if (k == "--trust") a.trust = v, a.have_trust = true;
        else if (k == "--digest") a.digest = v, a.have_digest = true;
        else if (k == "--threads") {
            char* end = nullptr;
            errno = 0;
            long t = std::strtol(v.c_str(), &end, 10);
            if (v.empty() || *end || errno || t < 1 || t > 1024) throw Error("--threads " + v + ": must be an integer >= 1");
            a.threads = static_cast<int>(t);
        } else {
            throw Error("unrecognized argument " + k + " (see --help)");
        }
    }
    if (a.bundle.empty()) {
        std::string self = self_exe();  // default: the folder murso-run lives in, as run.py's
        size_t slash = self.find_last_of('/');
        a.bundle = slash == std::string::npos ? "." : self.substr(0, slash);
    }
    return a;
}

// Test hook (tests/test_runner.py): the resize alone, on one image, as raw bytes (h, w, c interleaved).
static int dump_resize(int argc, char** argv) {
    if (argc != 8) throw Error("usage: murso-run --dump-resize area|pil_bilinear gray|rgb W H IMAGE OUT.raw");
    const std::string method = argv[2];
    Image img = decode_image(argv[6], std::string(argv[3]) == "gray");
    const int w = std::atoi(argv[4]), h = std::atoi(argv[5]);
    Image r = method == "pil_bilinear" ? pil_resize(img, w, h) : cv_resize(img, w, h, img.width > w);
    atomic_write(argv[7], std::string(r.pixels.begin(), r.pixels.end()));
    return 0;
}

static int run(const Args& a) {
    std::array<unsigned char, 32> key{};
    if (a.have_trust) key = read_public_key(a.trust);
    if (!a.verify_only && (a.images.empty() || a.out.empty()))
        throw Error("--images and --out are required (or use --verify-only)");
    Bundle b = verify_bundle(a.bundle, a.have_digest ? &a.digest : nullptr);
    if (a.have_trust) check_signature(b.manifest, key, join(a.bundle, MANIFEST));
    if (a.verify_only) {
        std::printf("%s: all %zu files match the manifest, no others; digest %s\n", a.bundle.c_str(),
                    b.manifest["files"].size(), b.digest.c_str());
        std::printf("%s: %s\n", a.bundle.c_str(),
                    a.have_trust ? "signature valid" : "hashes only: detects corruption, not tampering (use --trust KEY.pub)");
        return 0;
    }
    std::printf("bundle digest: %s (%s)\n", b.digest.c_str(), a.have_trust ? "signature valid" : "not signature-checked");
    std::vector<std::string> files = list_images(a.images);
    std::vector<std::pair<std::string, std::string>> inputs;
    for (auto it = b.manifest["files"].begin(); it != b.manifest["files"].end(); ++it)
        inputs.push_back({"bundle file", join(a.bundle, it.key())});
    inputs.push_back({"bundle manifest", join(a.bundle, MANIFEST)});
    std::string self = self_exe();
    if (!self.empty()) inputs.push_back({"program (this murso-run)", self});
    if (a.have_trust) inputs.push_back({"trusted key", a.trust});
    for (const auto& f : files) inputs.push_back({"image", join(a.images, f)});
    check_output("--out", a.out, inputs, a.bundle);
    if (!a.timing.empty()) {
        check_output("--timing", a.timing, inputs, a.bundle);
        if (realpath_of(a.timing) == realpath_of(a.out)) throw Error(a.timing + ": --timing and --out name the same file");
    }
    const Preprocess pre = read_preprocess(b.files.at(PREPROCESS_FILE), join(a.bundle, PREPROCESS_FILE));
    Model mdl;
    open_model(mdl, b, pre, a.threads > 0 ? a.threads : ncnn::get_physical_big_cpu_count());
    const Decoding dec = read_decoding(b.files.at(DECODING_FILE), join(a.bundle, DECODING_FILE), mdl.ori_len);
    std::string csv, timing = "filename,ms\r\n";
    std::vector<double> ms;
    std::vector<float> pos, ori;
    for (const auto& f : files) {
        const std::string p = join(a.images, f);
        auto t0 = std::chrono::steady_clock::now();
        const Image img = decode_image(p, pre.grayscale);
        infer(mdl, preprocess(img, pre), pos, ori, p);
        const Pose pose = decode_pose(pos, ori, dec);
        double dt = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
        csv += csv_row(f, pose);
        char buf[64];
        std::snprintf(buf, sizeof buf, ",%.3f\r\n", dt);
        timing += csv_field(f) + buf;
        ms.push_back(dt);
    }
    make_parents(a.out);
    atomic_write(a.out, csv);
    if (!a.timing.empty()) {
        make_parents(a.timing);
        atomic_write(a.timing, timing);
    }
    std::vector<double> sorted = ms;
    std::sort(sorted.begin(), sorted.end());
    double median = sorted.size() % 2 ? sorted[sorted.size() / 2]
                                      : 0.5 * (sorted[sorted.size() / 2 - 1] + sorted[sorted.size() / 2]);
    double mean = 0;
    for (double v : ms) mean += v / ms.size();
    const int threads = mdl.net.opt.num_threads;
    std::printf("%zu images -> %s; per image (decode + preprocess + inference, %d thread%s): median %.2f ms, mean %.2f ms\n",
                files.size(), a.out.c_str(), threads, threads == 1 ? "" : "s", median, mean);
    return 0;
}

}  // namespace murso

#ifndef MURSO_RUN_NO_MAIN
int main(int argc, char** argv) {
    signal(SIGINT, murso::on_signal);
    signal(SIGTERM, murso::on_signal);
    if (sodium_init() < 0) {
        std::fputs("murso-run: error: libsodium failed to initialise\n", stderr);
        return 2;
    }
    try {
        if (argc > 1 && std::string(argv[1]) == "--dump-resize") return murso::dump_resize(argc, argv);
        return murso::run(murso::parse_args(argc, argv));
    } catch (const murso::Error& e) {
        std::string msg = e.what();
        for (auto& c : msg)
            if (c == '\n' || c == '\r') c = ' ';
        std::fprintf(stderr, "murso-run: error: %s\n", msg.c_str());
    } catch (const std::bad_alloc&) {
        std::fputs("murso-run: error: out of memory\n", stderr);
    } catch (const std::exception& e) {
        std::fprintf(stderr, "murso-run: error: %s\n", e.what());
    }
    return 2;
}
#endif
