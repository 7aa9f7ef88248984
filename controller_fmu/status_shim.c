/* coopcl status shim: the FMU's binary, in front of pythonfmu's.
 *
 * pythonfmu 0.7 can report only fmi2OK, fmi2Discard (do_step returned False)
 * and fmi2Fatal (any Python exception, after which it frees the Python object
 * behind the instance). FMI 2.0 wants fmi2Error for a bad argument or a bad
 * parameter: the instance is still usable, the master may reset or free it.
 *
 * This library exports the FMI 2.0 Co-Simulation functions and forwards every
 * call to pythonfmu's library (shipped beside it as pythonfmu-export.so). It
 * hands pythonfmu its own logger: a call during which the slave logged a
 * message with status fmi2Error returns fmi2Error (unless the call already
 * returned something worse). Messages of status fmi2Error or worse always
 * reach the host's logger; the others only when the host turned logging on
 * (fmi2Instantiate's loggingOn, fmi2SetDebugLogging and its categories).
 * The text goes to the host as the format string with no arguments and every
 * '%' doubled.
 *
 * Fast path. pythonfmu's fmi2SetReal and fmi2GetReal build Python lists and call
 * into the interpreter (~3-4 us each). The slave keeps every Real in one numpy
 * array indexed by value reference (inputs, then outputs, then parameters) and
 * hands its address to this library while it is being created
 * (coopcl_shim_attach, called from the slave's __init__ inside fmi2Instantiate
 * or fmi2Reset). Then an fmi2SetReal whose value references are all inputs,
 * and an fmi2GetReal whose value references are all inputs or outputs, are done
 * here on that memory, without Python. Every other call (a parameter, an
 * output being set, an unknown value reference, an instance that did not
 * attach) goes to pythonfmu unchanged, with the same checks and errors. The
 * array is the slave's for its whole life (state restore copies into it); the
 * pointer is dropped before fmi2Reset re-creates the slave and after any call
 * that returned fmi2Fatal (pythonfmu then releases the slave).
 *
 * Otherwise it changes nothing: values, states and timing are pythonfmu's.
 * Built by controller_fmu/build.py with the system C compiler (Linux only).
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <stddef.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

/* The FMI 2.0 types this file needs (fmi2TypesPlatform.h, fmi2FunctionTypes.h). */
typedef void* fmi2Component;
typedef void* fmi2ComponentEnvironment;
typedef void* fmi2FMUstate;
typedef unsigned int fmi2ValueReference;
typedef double fmi2Real;
typedef int fmi2Integer;
typedef int fmi2Boolean;
typedef char fmi2Char;
typedef const fmi2Char* fmi2String;
typedef char fmi2Byte;
typedef enum { fmi2OK, fmi2Warning, fmi2Discard, fmi2Error, fmi2Fatal, fmi2Pending } fmi2Status;
typedef enum { fmi2ModelExchange, fmi2CoSimulation } fmi2Type;
typedef enum { fmi2DoStepStatus, fmi2PendingStatus, fmi2LastSuccessfulTime, fmi2Terminated } fmi2StatusKind;
typedef void (*fmi2CallbackLogger)(fmi2ComponentEnvironment, fmi2String, fmi2Status, fmi2String, fmi2String, ...);
typedef void* (*fmi2CallbackAllocateMemory)(size_t, size_t);
typedef void (*fmi2CallbackFreeMemory)(void*);
typedef void (*fmi2StepFinished)(fmi2ComponentEnvironment, fmi2Status);
typedef struct {
    fmi2CallbackLogger logger;
    fmi2CallbackAllocateMemory allocateMemory;
    fmi2CallbackFreeMemory freeMemory;
    fmi2StepFinished stepFinished;
    fmi2ComponentEnvironment componentEnvironment;
} fmi2CallbackFunctions;

#define EXPORT __attribute__((visibility("default")))
#define INNER_NAME "pythonfmu-export.so"

typedef struct {
    fmi2Component inner;
    fmi2CallbackFunctions host;  /* the host's callbacks */
    fmi2CallbackFunctions mine;  /* what pythonfmu gets: it keeps this pointer */
    int host_logging;
    size_t n_categories;
    char** categories;
    int error_logged;  /* set by the logger during the current call */
    double* data;      /* the slave's value array (coopcl_shim_attach), or NULL: all through pythonfmu */
    size_t n_in;       /* value references [0, n_in) are inputs */
    size_t n_io;       /* [n_in, n_io) are outputs */
} Shim;

/* The instance whose slave is being created on this thread (inside fmi2Instantiate or fmi2Reset). */
static __thread Shim* attaching;

/* Every other FMI function that takes an instance and returns a status:
 * X(name, parameters, arguments passed on). */
#define FMI2_FORWARDED(X) \
    X(fmi2SetupExperiment, (fmi2Component c, fmi2Boolean a, fmi2Real b, fmi2Real d, fmi2Boolean e, fmi2Real f), \
      (s->inner, a, b, d, e, f)) \
    X(fmi2EnterInitializationMode, (fmi2Component c), (s->inner)) \
    X(fmi2ExitInitializationMode, (fmi2Component c), (s->inner)) \
    X(fmi2Terminate, (fmi2Component c), (s->inner)) \
    X(fmi2GetInteger, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Integer v[]), \
      (s->inner, vr, n, v)) \
    X(fmi2GetBoolean, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Boolean v[]), \
      (s->inner, vr, n, v)) \
    X(fmi2GetString, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2String v[]), \
      (s->inner, vr, n, v)) \
    X(fmi2SetInteger, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Integer v[]), \
      (s->inner, vr, n, v)) \
    X(fmi2SetBoolean, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Boolean v[]), \
      (s->inner, vr, n, v)) \
    X(fmi2SetString, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2String v[]), \
      (s->inner, vr, n, v)) \
    X(fmi2GetFMUstate, (fmi2Component c, fmi2FMUstate* st), (s->inner, st)) \
    X(fmi2SetFMUstate, (fmi2Component c, fmi2FMUstate st), (s->inner, st)) \
    X(fmi2FreeFMUstate, (fmi2Component c, fmi2FMUstate* st), (s->inner, st)) \
    X(fmi2SerializedFMUstateSize, (fmi2Component c, fmi2FMUstate st, size_t* size), (s->inner, st, size)) \
    X(fmi2SerializeFMUstate, (fmi2Component c, fmi2FMUstate st, fmi2Byte b[], size_t size), \
      (s->inner, st, b, size)) \
    X(fmi2DeSerializeFMUstate, (fmi2Component c, const fmi2Byte b[], size_t size, fmi2FMUstate* st), \
      (s->inner, b, size, st)) \
    X(fmi2GetDirectionalDerivative, (fmi2Component c, const fmi2ValueReference u[], size_t nu, \
      const fmi2ValueReference z[], size_t nz, const fmi2Real du[], fmi2Real dz[]), (s->inner, u, nu, z, nz, du, dz)) \
    X(fmi2SetRealInputDerivatives, (fmi2Component c, const fmi2ValueReference vr[], size_t n, \
      const fmi2Integer order[], const fmi2Real v[]), (s->inner, vr, n, order, v)) \
    X(fmi2GetRealOutputDerivatives, (fmi2Component c, const fmi2ValueReference vr[], size_t n, \
      const fmi2Integer order[], fmi2Real v[]), (s->inner, vr, n, order, v)) \
    X(fmi2DoStep, (fmi2Component c, fmi2Real t, fmi2Real h, fmi2Boolean no_prior), (s->inner, t, h, no_prior)) \
    X(fmi2CancelStep, (fmi2Component c), (s->inner)) \
    X(fmi2GetStatus, (fmi2Component c, const fmi2StatusKind k, fmi2Status* v), (s->inner, k, v)) \
    X(fmi2GetRealStatus, (fmi2Component c, const fmi2StatusKind k, fmi2Real* v), (s->inner, k, v)) \
    X(fmi2GetIntegerStatus, (fmi2Component c, const fmi2StatusKind k, fmi2Integer* v), (s->inner, k, v)) \
    X(fmi2GetBooleanStatus, (fmi2Component c, const fmi2StatusKind k, fmi2Boolean* v), (s->inner, k, v)) \
    X(fmi2GetStringStatus, (fmi2Component c, const fmi2StatusKind k, fmi2String* v), (s->inner, k, v))

/* Forwarded too, but written out below: the fast path, and attaching around fmi2Reset. */
#define FMI2_OWN(X) \
    X(fmi2Reset, (fmi2Component c), (s->inner)) \
    X(fmi2GetReal, (fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[]), (s->inner, vr, n, v)) \
    X(fmi2SetReal, (fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[]), \
      (s->inner, vr, n, v))

#define DECLARE(name, params, args) typedef fmi2Status (*name##_t) params; static name##_t p_##name;
FMI2_FORWARDED(DECLARE)
FMI2_OWN(DECLARE)
typedef fmi2Component (*fmi2Instantiate_t)(fmi2String, fmi2Type, fmi2String, fmi2String,
                                           const fmi2CallbackFunctions*, fmi2Boolean, fmi2Boolean);
typedef void (*fmi2FreeInstance_t)(fmi2Component);
static fmi2Instantiate_t p_fmi2Instantiate;
static fmi2FreeInstance_t p_fmi2FreeInstance;

static void* inner_lib;
static char load_error[8192];  /* room for the path and dlerror() */

__attribute__((constructor)) static void load_inner(void)
{
    Dl_info info;
    char path[4096];
    if (!dladdr((void*)&load_inner, &info) || info.dli_fname == NULL) {
        snprintf(load_error, sizeof load_error, "coopcl status shim: cannot find its own path");
        return;
    }
    const char* slash = strrchr(info.dli_fname, '/');
    size_t dir = slash ? (size_t)(slash - info.dli_fname + 1) : 0;
    if (dir + sizeof INNER_NAME > sizeof path) {
        snprintf(load_error, sizeof load_error, "coopcl status shim: path too long");
        return;
    }
    memcpy(path, info.dli_fname, dir);
    memcpy(path + dir, INNER_NAME, sizeof INNER_NAME);
    inner_lib = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (inner_lib == NULL) {
        snprintf(load_error, sizeof load_error, "coopcl status shim: cannot load %s: %s", path, dlerror());
        return;
    }
#define LOOKUP(name, params, args) p_##name = (name##_t)dlsym(inner_lib, #name);
    FMI2_FORWARDED(LOOKUP)
    FMI2_OWN(LOOKUP)
    LOOKUP(fmi2Instantiate, , )
    LOOKUP(fmi2FreeInstance, , )
    if (p_fmi2Instantiate == NULL || p_fmi2FreeInstance == NULL || p_fmi2DoStep == NULL) {
        snprintf(load_error, sizeof load_error, "coopcl status shim: %s lacks the FMI 2.0 functions", path);
    }
}

__attribute__((destructor)) static void unload_inner(void)
{
    if (inner_lib != NULL) {
        dlclose(inner_lib);
        inner_lib = NULL;
    }
}

static int category_on(const Shim* s, fmi2String category)
{
    if (!s->host_logging) return 0;
    if (s->n_categories == 0) return 1;
    for (size_t i = 0; i < s->n_categories; ++i) {
        if (category != NULL && strcmp(s->categories[i], category) == 0) return 1;
    }
    return 0;
}

/* pythonfmu passes the text itself as the format string, with no arguments. Pass text on the same
 * way (hosts that cannot format variadic arguments, such as a ctypes logger, then still get the
 * text), with every '%' doubled so that hosts that do format get the text back. */
static void send_text(const fmi2CallbackFunctions* cb, fmi2String instance, fmi2Status status, fmi2String category,
                      const char* text)
{
    if (cb->logger == NULL) return;
    if (text == NULL) text = "";
    size_t extra = 0, len = strlen(text);
    for (size_t i = 0; i < len; ++i) extra += text[i] == '%';
    char* escaped = (char*)malloc(len + extra + 1);
    if (escaped == NULL) return;
    char* out = escaped;
    for (size_t i = 0; i < len; ++i) {
        *out++ = text[i];
        if (text[i] == '%') *out++ = '%';
    }
    *out = '\0';
    cb->logger(cb->componentEnvironment, instance, status, category ? category : "", escaped);
    free(escaped);
}

static void shim_logger(fmi2ComponentEnvironment env, fmi2String instance, fmi2Status status, fmi2String category,
                        fmi2String message, ...)
{
    Shim* s = (Shim*)env;
    if (status >= fmi2Error) s->error_logged = 1;
    if (status >= fmi2Error || category_on(s, category)) send_text(&s->host, instance, status, category, message);
}

static fmi2Status finish(Shim* s, fmi2Status status)
{
    if (s->error_logged && status < fmi2Error) status = fmi2Error;
    s->error_logged = 0;
    if (status == fmi2Fatal) s->data = NULL;  /* pythonfmu has released the slave, and its array */
    return status;
}

static void clear_categories(Shim* s)
{
    for (size_t i = 0; i < s->n_categories; ++i) free(s->categories[i]);
    free(s->categories);
    s->categories = NULL;
    s->n_categories = 0;
}

EXPORT const char* fmi2GetTypesPlatform(void) { return "default"; }

EXPORT const char* fmi2GetVersion(void) { return "2.0"; }

EXPORT fmi2Component fmi2Instantiate(fmi2String name, fmi2Type type, fmi2String guid, fmi2String resources,
                                     const fmi2CallbackFunctions* functions, fmi2Boolean visible,
                                     fmi2Boolean loggingOn)
{
    if (functions == NULL) return NULL;
    if (p_fmi2Instantiate == NULL || load_error[0] != '\0') {
        send_text(functions, name, fmi2Fatal, "", load_error);
        return NULL;
    }
    Shim* s = (Shim*)calloc(1, sizeof(Shim));
    if (s == NULL) return NULL;
    s->host = *functions;
    s->mine = *functions;
    s->mine.logger = shim_logger;
    s->mine.stepFinished = NULL;  /* pythonfmu never steps asynchronously */
    s->mine.componentEnvironment = s;
    s->host_logging = loggingOn;
    /* pythonfmu drops every message when its logging is off: keep it on, filter here. */
    Shim* outer = attaching;
    attaching = s;  /* the slave's __init__ attaches its value array to this instance */
    s->inner = p_fmi2Instantiate(name, type, guid, resources, &s->mine, visible, 1);
    attaching = outer;
    s->error_logged = 0;
    if (s->inner == NULL) {
        free(s);
        return NULL;
    }
    return s;
}

EXPORT void fmi2FreeInstance(fmi2Component c)
{
    Shim* s = (Shim*)c;
    if (s == NULL) return;
    s->data = NULL;
    p_fmi2FreeInstance(s->inner);
    clear_categories(s);
    free(s);
}

EXPORT fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t n, const fmi2String cats[])
{
    Shim* s = (Shim*)c;
    if (s == NULL) return fmi2Error;
    clear_categories(s);
    s->host_logging = loggingOn;
    if (n > 0 && cats != NULL) {
        s->categories = (char**)calloc(n, sizeof(char*));
        if (s->categories == NULL) return fmi2Error;
        for (size_t i = 0; i < n; ++i) {
            s->categories[i] = strdup(cats[i] ? cats[i] : "");
            s->n_categories = i + 1;
        }
    }
    return fmi2OK;
}

#define DEFINE(name, params, args) \
    EXPORT fmi2Status name params \
    { \
        Shim* s = (Shim*)c; \
        if (s == NULL || p_##name == NULL) return fmi2Error; \
        s->error_logged = 0; \
        return finish(s, p_##name args); \
    }
FMI2_FORWARDED(DEFINE)

/* Called by the slave's __init__ (through ctypes) with its value array: n_in inputs, then n_out outputs,
 * then the parameters. Attaches it to the instance being instantiated or reset on this thread, once.
 * Returns 1 if attached, 0 if there is no such instance (the slave runs in pythonfmu's builder, say). */
EXPORT int coopcl_shim_attach(double* data, size_t n_in, size_t n_out)
{
    Shim* s = attaching;
    if (s == NULL || data == NULL) return 0;
    attaching = NULL;
    s->data = data;
    s->n_in = n_in;
    s->n_io = n_in + n_out;
    return 1;
}

/* 1 if every value reference is below `end` (and the arrays exist). */
static int all_below(const fmi2ValueReference vr[], size_t n, const void* values, size_t end)
{
    if (n > 0 && (vr == NULL || values == NULL)) return 0;
    for (size_t i = 0; i < n; ++i) {
        if (vr[i] >= end) return 0;
    }
    return 1;
}

EXPORT fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, const fmi2Real v[])
{
    Shim* s = (Shim*)c;
    if (s == NULL || p_fmi2SetReal == NULL) return fmi2Error;
    if (s->data != NULL && all_below(vr, n, v, s->n_in)) {  /* inputs only: what the slave's set_real does */
        for (size_t i = 0; i < n; ++i) s->data[vr[i]] = v[i];
        return fmi2OK;
    }
    s->error_logged = 0;
    return finish(s, p_fmi2SetReal(s->inner, vr, n, v));
}

EXPORT fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t n, fmi2Real v[])
{
    Shim* s = (Shim*)c;
    if (s == NULL || p_fmi2GetReal == NULL) return fmi2Error;
    if (s->data != NULL && all_below(vr, n, v, s->n_io)) {  /* inputs and outputs: as the slave's get_real */
        for (size_t i = 0; i < n; ++i) v[i] = s->data[vr[i]];
        return fmi2OK;
    }
    s->error_logged = 0;
    return finish(s, p_fmi2GetReal(s->inner, vr, n, v));
}

EXPORT fmi2Status fmi2Reset(fmi2Component c)
{
    Shim* s = (Shim*)c;
    if (s == NULL || p_fmi2Reset == NULL) return fmi2Error;
    s->data = NULL;  /* pythonfmu releases the slave and creates a new one, which attaches its own array */
    s->error_logged = 0;
    Shim* outer = attaching;
    attaching = s;
    fmi2Status status = p_fmi2Reset(s->inner);
    attaching = outer;
    return finish(s, status);
}
